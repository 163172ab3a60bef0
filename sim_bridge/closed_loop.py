"""The whole loop in one process: SimEnv, WholeBodyController and a chunk policy in lockstep.

    loop = ClosedLoop("serving", policy)                # policy: reset() + plan(obs)
    result = loop.run_episode(seed=1_000_000)           # EpisodeResult: success, guard, peak force…

What runs is what the three ROS nodes run, without ROS and without the wall clock:

* the simulator (`SimEnv`, the physics of ``sim_bridge_node``), stepped 10 ms at a time;
* the controller (`mof_core.control.controller.WholeBodyController`, the class
  ``controller_node`` wraps) at 100 Hz, configured from the same parameter files the node is
  given by `mof sim` (``config/controller.yaml`` then ``config/controller_sim.yaml``), fed each
  cycle with the joint states, the odometry and both wrist wrenches stamped with sim time, as
  ``sim_bridge_node`` publishes them at 100 Hz;
* the policy, asked for a chunk when one is due on the sim clock:

      due ⇔ no chunk yet  ∨  t − t_last ≥ replan_period          (t_last: the last chunk's stamp)

  as `mof_core.policy_runner.PolicyRunner.due` decides in ``policy_node``. The chunk is stamped
  with its observation's time t (action i is the target for t + i·dt, in the base frame at t).
  Inference takes time on a robot: by default the chunk reaches the controller at t + L, L the
  measured wall-clock latency of `plan` (the controller keeps executing the previous chunk
  meanwhile, as it would); ``zero_latency`` hands it over at t.

A chunk policy is anything with ``reset()`` and ``plan(obs) -> (actions (H, dim), info)`` (or
just the actions), the actions in the base frame of ``obs`` (``obs`` is `SimEnv.observation`).
It may also have ``seed(seed)`` (called after ``reset`` with the episode's seed: `LearnedPolicy`
seeds its sampling noise), ``observe(env)`` (called every control cycle: `LearnedPolicy` feeds its
`PolicyRunner` the way ``policy_node`` is fed), ``needs_images`` (cameras to render),
``channel_names`` (its action layout; default the 20-D bimanual one) and ``finished(obs)``
(whether its plan is over: with ``stop_when_finished`` the episode ends there, as a scripted
demonstration does).
``info`` may carry ``stamp`` (s; default ``obs["time"]``), ``router_weights`` (steps × experts)
and ``expert_names``.

Per episode (`EpisodeResult`): success (the task's check every 0.1 s of sim time, ending the
episode early on success as `mof sim` does, else at the time limit, by default twice the task's
own as in `mof sim`), whether the wrench guard latched (when, which side, why), the peak wrist
force and torque over every control cycle (what the guard judges), the base's planar path
length and net displacement, the chunks sent and refused, and optionally a recording at the
action rate: observation at t_k = t_0 + k·dt and the action the controller was given for t_k,
converted to the odometry frame with the base pose at its chunk's stamp (the episode store's
convention), plus both wrist wrenches at t_k.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from mof_core import robot_model as rm
from mof_core.action_space import ActionLayout
from mof_core.analysis.router_plot import late_phase_weights
from mof_core.control.chunk import ActionChunkData
from mof_core.control.config import DEFAULT_YAML, SIM_YAML, ControllerConfig
from mof_core.control.controller import LATCHED, WholeBodyController
from sim_bridge.actuation import JointCommand
from sim_bridge.sim_env import SimEnv
from sim_bridge.tasks import Task, controller_overrides, make_task

#: `mof sim` gives an episode this many times the task's own time limit (mof_ros.sim_cli).
TIME_LIMIT_FACTOR = 2.0
#: Sim seconds between two success checks (the episode ends at the first that succeeds).
SUCCESS_CHECK_PERIOD = 0.1
#: After a refused plan, ask again this much later (policy_node's check period).
PLAN_RETRY_PERIOD = 0.05
#: Keys of an observation that go into a recording (plus every ``objects/`` and ``images/`` key).
RECORDED_KEYS = ("ee_left", "ee_right", "gripper", "base_pose", "joint_pos")


class ChunkPolicy(Protocol):
    """What `ClosedLoop` drives (see the module doc for the optional hooks)."""

    def reset(self) -> None: ...

    def plan(self, obs: dict[str, np.ndarray]) -> Any: ...


def sim_controller_config(task: str | Task | None = None) -> ControllerConfig:
    """The controller's configuration in simulation: the files `mof sim` gives controller_node, and
    for ``task`` (a name or a Task; None: no task) the parameters the task sets on top
    (`sim_bridge.tasks.controller_overrides`: a fixed-base task runs with ``ik.base_enabled =
    false``), as `mof sim` and sim.launch.py pass them to controller_node."""
    config = ControllerConfig.from_yaml(DEFAULT_YAML, SIM_YAML)
    if task is None:
        return config
    flat = config.to_flat()
    overrides = controller_overrides(make_task(task))
    unknown = sorted(set(overrides) - set(flat))
    if unknown:
        raise ValueError(f"task {task!r} overrides controller parameters {unknown} that do not exist")
    return ControllerConfig.from_flat({**flat, **overrides})


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Timing of the loop (sim seconds)."""

    replan_period: float = 1.6
    action_dt: float = 0.2
    #: True: a chunk reaches the controller at its stamp; False: after the measured latency.
    zero_latency: bool = False
    #: A fixed inference latency (s) instead of the measured one (reproducible experiments).
    fixed_latency_s: float | None = None
    #: Episode length; None: TIME_LIMIT_FACTOR × the task's time limit (as `mof sim`).
    episode_time: float | None = None
    stop_on_success: bool = True
    #: End the episode once the policy's ``finished(obs)`` says its plan is over (scripted demos).
    stop_when_finished: bool = False
    #: Record observations, actions and wrenches at the action rate.
    record: bool = False
    #: Transport delays (s, rounded to control cycles) of the three-process loop: the controller
    #: sees the joint states, odometry and wrenches of ``state_delay_s`` ago (stamped with their
    #: own time), and the simulator applies a command ``command_delay_s`` after the controller
    #: computed it. 0: lockstep. ``mof sim`` on a loaded machine measures tens of ms for each.
    state_delay_s: float = 0.0
    command_delay_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("replan_period", "action_dt"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ClosedLoopConfig.{name} must be > 0 s, got {value!r}")
        if self.fixed_latency_s is not None and not (math.isfinite(self.fixed_latency_s) and self.fixed_latency_s >= 0):
            raise ValueError(f"ClosedLoopConfig.fixed_latency_s must be >= 0 s or None, got {self.fixed_latency_s!r}")
        if self.episode_time is not None and not (math.isfinite(self.episode_time) and self.episode_time > 0):
            raise ValueError(f"ClosedLoopConfig.episode_time must be > 0 s or None, got {self.episode_time!r}")
        for name in ("state_delay_s", "command_delay_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 <= value <= 1.0):
                raise ValueError(f"ClosedLoopConfig.{name} must be in [0, 1] s, got {value!r}")


@dataclass
class EpisodeResult:
    """One closed-loop episode (times in sim seconds from the episode's start)."""

    seed: int
    success: bool
    duration_s: float
    guard_latched: bool
    guard_latch_time_s: float | None
    guard_reason: str
    #: First time a wrist wrench exceeded the guard's limits (whether or not the guard latched).
    first_over_limit_s: float | None
    peak_wrist_force_n: float
    peak_wrist_torque_nm: float
    base_travel_m: float
    base_displacement_m: float
    chunks: int
    chunks_refused: int
    #: plan() calls that raised ValueError (retried 0.05 s later, as policy_node does)
    plans_refused: int
    refusals: list[str]
    mean_latency_s: float
    wall_s: float
    #: CPU seconds of this process for the episode (a loaded machine's wall time overstates it).
    cpu_s: float
    #: At the first over-limit wrench, what the hand over the limit touched ("left: ee_finger_l1 –
    #: mug_left 95.3 N", the largest first; `HandWrench.contacts`); empty if never over.
    first_over_limit_contacts: list[str] = field(default_factory=list)
    #: (stamp, hand-over time) of every chunk, s from the episode's start.
    chunk_times: list[tuple[float, float]] = field(default_factory=list)
    router_weights: list[np.ndarray] = field(default_factory=list)
    expert_names: tuple[str, ...] = ()
    steps: dict[str, list[np.ndarray]] | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly summary (no recorded arrays; router weights as per-chunk means)."""
        out: dict[str, Any] = {
            "seed": self.seed,
            "success": self.success,
            "duration_s": round(self.duration_s, 3),
            "guard_latched": self.guard_latched,
            "guard_latch_time_s": None if self.guard_latch_time_s is None else round(self.guard_latch_time_s, 3),
            "guard_reason": self.guard_reason,
            "first_over_limit_s": None if self.first_over_limit_s is None else round(self.first_over_limit_s, 3),
            "peak_wrist_force_n": round(self.peak_wrist_force_n, 2),
            "peak_wrist_torque_nm": round(self.peak_wrist_torque_nm, 3),
            "base_travel_m": round(self.base_travel_m, 4),
            "base_displacement_m": round(self.base_displacement_m, 4),
            "chunks": self.chunks,
            "chunks_refused": self.chunks_refused,
            "plans_refused": self.plans_refused,
            "mean_latency_s": round(self.mean_latency_s, 5),
            "wall_s": round(self.wall_s, 3),
            "cpu_s": round(self.cpu_s, 3),
            "real_time_factor": round(self.duration_s / self.wall_s, 3) if self.wall_s > 0 else None,
        }
        if self.first_over_limit_contacts:
            out["first_over_limit_contacts"] = self.first_over_limit_contacts
        if self.refusals:
            out["refusals"] = self.refusals[:5]
        if self.router_weights:
            out["expert_names"] = list(self.expert_names)
            out["router_weights_per_chunk"] = [np.asarray(w).mean(axis=0).round(4).tolist() for w in self.router_weights]
            # what the router analysis reads (`RouterEpisode.from_summary`): every handed-over
            # chunk's stamp and its late-phase weights (the mean of the last 4 denoising steps)
            n = min(len(self.chunk_times), len(self.router_weights))
            out["chunk_stamps_s"] = [round(self.chunk_times[i][0], 4) for i in range(n)]
            out["router_late_weights_per_chunk"] = (
                late_phase_weights(np.stack([np.asarray(w) for w in self.router_weights[:n]])).round(6).tolist() if n else []
            )
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """The recording as arrays over the T action steps (float32; images uint8)."""
        if self.steps is None:
            raise ValueError("the episode was not recorded (ClosedLoopConfig.record=False)")
        out: dict[str, np.ndarray] = {}
        for key, values in self.steps.items():
            arr = np.stack(values)
            out[key] = arr if key.startswith("images/") else arr.astype(np.float32)
        return out


def _pose(p: np.ndarray, c1: np.ndarray, c2: np.ndarray) -> np.ndarray:
    """4×4 pose from a position and the first two rotation columns (Gram-Schmidt)."""
    x = c1 / np.linalg.norm(c1)
    y = c2 - (x @ c2) * x
    y = y / np.linalg.norm(y)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, np.cross(x, y), p
    return t


def transform_actions(actions: np.ndarray, transform: np.ndarray, layout: ActionLayout | None = None) -> np.ndarray:
    """Actions (…, dim) with every arm's pose left-multiplied by ``transform`` (4×4): ᵃT = ᵃT_b · ᵇT.

    Grippers are unchanged. odom → base of a step: ``transform = inv(base_pose)``; base → odom:
    ``transform = base_pose``.
    """
    layout = layout or ActionLayout.bimanual()
    a = np.array(actions, dtype=float, copy=True)
    flat = a.reshape(-1, a.shape[-1])
    for row in flat:
        for arm in layout.arms:
            pose = transform @ _pose(row[arm.position], row[arm.rot_col1], row[arm.rot_col2])
            row[arm.position], row[arm.rot_col1], row[arm.rot_col2] = pose[:3, 3], pose[:3, 0], pose[:3, 1]
    return a


class ReplayPolicy:
    """Replays recorded absolute actions (T, dim), odometry frame, as chunks from the live state.

    Action k is the target for t₀ + k·dt (t₀: the episode's first observation); a chunk planned
    at t holds actions k … k+H−1, k = round((t − t₀)/dt) (the last one repeated past the end),
    in the base frame of the observation — what a perfect policy that memorized the demo sends.
    """

    def __init__(self, actions: np.ndarray, horizon: int = 16, action_dt: float = 0.2) -> None:
        actions = np.asarray(actions, dtype=float)
        if actions.ndim != 2 or actions.shape[0] == 0:
            raise ValueError(f"ReplayPolicy needs actions of shape (T > 0, dim), got {actions.shape}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.actions = actions
        self.horizon = int(horizon)
        self.action_dt = float(action_dt)
        self._t0: float | None = None

    def reset(self) -> None:
        self._t0 = None

    def plan(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[str, Any]]:
        t = float(obs["time"])
        if self._t0 is None:
            self._t0 = t
        k = round((t - self._t0) / self.action_dt)
        idx = np.minimum(np.arange(k, k + self.horizon), len(self.actions) - 1)
        return transform_actions(self.actions[idx], np.linalg.inv(obs["base_pose"])), {}


class LearnedPolicy:
    """A checkpoint run through `mof_core.policy_runner.PolicyRunner`, fed as policy_node feeds it.

    Each control cycle (`observe`) the runner gets the joint states, the base pose and (when the
    checkpoint observes objects) the object poses in the base frame, stamped with sim time
    (policy_node's /joint_states, /odom and object-pose callbacks), and each camera the policy
    uses every 0.1 s (sim_bridge_node's camera rate); `plan` builds the runner's aligned window at
    the observation's time, runs the policy and returns its chunk, stamped with the window's time.
    The loop leaves out the cycles the next window cannot reach (`observation_reach`): the
    policy's inputs are those of feeding every cycle, at a quarter of the cost.
    """

    def __init__(self, policy: Any, runner_config: Any = None, camera_period: float = 0.1) -> None:
        from mof_core.policy_runner import PolicyRunner, RunnerConfig

        self.runner = PolicyRunner(policy, runner_config or RunnerConfig())
        self.needs_images = tuple(self.runner.cameras)
        self.channel_names = self.runner.channel_names
        self.camera_period = float(camera_period)
        self._next_camera = -math.inf

    @classmethod
    def from_checkpoint(cls, path: str, device: str = "cpu", replan_period: float = 1.6) -> LearnedPolicy:
        from mof_core.policy_runner import RunnerConfig
        from mof_core.train.checkpoint import load_policy

        policy = load_policy(path, device)
        return cls(policy, RunnerConfig(replan_period=replan_period))

    @property
    def horizon(self) -> int:
        return self.runner.horizon

    def observation_reach(self) -> float | None:
        """How far back (s) from a plan's time its observation window can pick samples:
        (n_obs − 1)·dt_obs + the tolerance (`ObservationHistory.window` takes the sample nearest
        to each step, within the tolerance). None when every cycle must be fed: a policy with
        cameras renders on its own 0.1 s schedule, which skipped cycles would shift."""
        if self.needs_images:
            return None
        cfg = self.runner.history.config
        return (cfg.n_obs_steps - 1) * cfg.dt_obs + cfg.effective_tolerance

    def reset(self) -> None:
        self.runner.reset()
        self._next_camera = -math.inf

    def seed(self, seed: int) -> None:
        """Seed the sampling noise (torch's global generator, which the policy draws from), so an
        episode's result depends on its seed only, not on which worker ran which episodes before."""
        import torch

        torch.manual_seed(seed)

    def observe(self, env: SimEnv) -> None:
        stamp_ns = round(env.time * 1e9)
        names, position, _ = env.joint_state()
        self.runner.add_joint_state(stamp_ns, names, position)
        self.runner.add_base_pose(stamp_ns, env.base_pose())
        if self.runner.objects:  # sim_bridge_node's /mof/object_poses: the task's objects, base frame at the stamp
            objects = env.object_poses_base()
            self.runner.add_objects(stamp_ns, list(objects), np.stack(list(objects.values())))
        if self.needs_images and env.time >= self._next_camera - 1e-9:
            self._next_camera = env.time + self.camera_period
            for camera, image in env.render().items():
                self.runner.add_image(camera, stamp_ns, image)

    def plan(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[str, Any]]:
        chunk = self.runner.plan(round(float(obs["time"]) * 1e9))
        self.runner.accept(chunk)
        info = {"stamp": chunk.data.stamp, "router_weights": chunk.router_per_step,
                "expert_names": chunk.expert_names, "latency_s": chunk.latency_s}  # fmt: skip
        return chunk.data.actions, info


@dataclass
class _State:
    """What sim_bridge_node publishes in one cycle: joint states, base pose, both wrenches."""

    time: float
    names: tuple[str, ...]
    position: np.ndarray
    base_pose: np.ndarray
    wrench: np.ndarray


@dataclass
class _Chunk:
    data: ActionChunkData
    actions: np.ndarray
    base_at_stamp: np.ndarray
    release: float


class ClosedLoop:
    """Runs episodes of one task with one policy (see the module doc)."""

    def __init__(
        self,
        task: Any,
        policy: ChunkPolicy,
        config: ClosedLoopConfig | None = None,
        controller_config: ControllerConfig | None = None,
        env: SimEnv | None = None,
        channel_names: Sequence[str] | None = None,
    ) -> None:
        from sim_bridge.model import SimModelConfig

        self.config = config or ClosedLoopConfig()
        self.policy = policy
        cameras = tuple(getattr(policy, "needs_images", ()) or ())
        self.env = env if env is not None else SimEnv(task, SimModelConfig(cameras=cameras))
        self.controller_config = controller_config or sim_controller_config(self.env.task)
        missing = [c for c in cameras if c not in self.env.config.cameras]
        if missing:
            raise ValueError(f"the policy observes cameras {missing} that the SimEnv does not render")
        names = channel_names or getattr(policy, "channel_names", None) or ActionLayout.bimanual().channel_names
        self.channel_names = tuple(names)
        self.pin_model = rm.build_pinocchio_model(self.controller_config.model_path or None)
        self._cycle = self.controller_config.dt
        self._images = bool(self.env.config.cameras)
        self._state_delay_cycles = round(self.config.state_delay_s / self._cycle)
        self._command_delay_cycles = round(self.config.command_delay_s / self._cycle)

    @property
    def episode_time(self) -> float:
        if self.config.episode_time is not None:
            return self.config.episode_time
        return TIME_LIMIT_FACTOR * float(self.env.task.time_limit)

    def _feed(
        self, controller: WholeBodyController, t: float, in_transit: collections.deque[_State]
    ) -> tuple[float, float, np.ndarray]:
        """Measure the state at t, hand the controller the one ``state_delay_s`` old; the live peaks."""
        env = self.env
        names, position, _ = env.joint_state()  # fresh copies
        wrench = env.wrench.compute_both(env.data)
        per_hand = wrench.reshape(2, 2, 3)  # (hand, force | torque, xyz)
        norms = np.sqrt(np.einsum("hkx,hkx->hk", per_hand, per_hand))
        peak_f, peak_t = float(norms[:, 0].max()), float(norms[:, 1].max())
        in_transit.append(_State(t, names, position, env.base_pose(), wrench))
        while len(in_transit) > self._state_delay_cycles + 1:
            in_transit.popleft()
        if len(in_transit) > self._state_delay_cycles:  # nothing has arrived yet in the first cycles
            state = in_transit[0]
            controller.set_joint_state(state.time, state.names, state.position)
            controller.set_odom(state.time, state.base_pose)
            for k, side in enumerate(("left", "right")):
                controller.set_wrench(side, state.time, state.wrench[6 * k : 6 * k + 3], state.wrench[6 * k + 3 : 6 * k + 6])
        return peak_f, peak_t, wrench

    def _over_limit_contacts(self, wrench: np.ndarray, force_limit: float, torque_limit: float) -> list[str]:
        """What each hand over a limit touches, as ``EpisodeResult.first_over_limit_contacts``."""
        out: list[str] = []
        for k, side in enumerate(("left", "right")):
            force, torque = np.linalg.norm(wrench[6 * k : 6 * k + 3]), np.linalg.norm(wrench[6 * k + 3 : 6 * k + 6])
            if force > force_limit or torque > torque_limit:
                out += [f"{side}: {hand} – {other} {f:.1f} N" for hand, other, f in self.env.wrench.contacts(self.env.data, side)[:4]]
        return out

    def run_episode(self, seed: int) -> EpisodeResult:
        cfg, env, policy = self.config, self.env, self.policy
        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        env.reset(seed)
        policy.reset()
        seed_policy = getattr(policy, "seed", None)
        if seed_policy is not None:  # its sampling noise too: an episode is a function of its seed
            seed_policy(int(seed))
        controller = WholeBodyController(config=self.controller_config, model=self.pin_model)
        observe = getattr(policy, "observe", None)
        reach = getattr(policy, "observation_reach", lambda: None)()
        finished = getattr(policy, "finished", None) if cfg.stop_when_finished else None
        t_start = env.time
        t_end = t_start + self.episode_time
        n_cycles = round(self.episode_time / self._cycle)
        cycles_per_step = round(cfg.action_dt / self._cycle)
        cycles_per_check = max(1, round(SUCCESS_CHECK_PERIOD / self._cycle))
        last_stamp: float | None = None
        pending: _Chunk | None = None
        executing: _Chunk | None = None
        chunks, refused, plan_errors = 0, 0, 0
        retry_at = -math.inf
        refusals: list[str] = []
        latencies: list[float] = []
        router: list[np.ndarray] = []
        experts: tuple[str, ...] = ()
        steps: dict[str, list[np.ndarray]] | None = {} if cfg.record else None
        peak_f = peak_t = 0.0
        latched_at: float | None = None
        over_at: float | None = None
        over_contacts: list[str] = []
        chunk_times: list[tuple[float, float]] = []
        guard = self.controller_config.guard
        guard_reason = ""
        success = False
        base_prev = env.base_pose()[:2, 3].copy()
        base_first = base_prev.copy()
        travel = 0.0
        t = t_start
        states: collections.deque[_State] = collections.deque()
        commands: collections.deque[JointCommand | None] = collections.deque()
        for cycle in range(n_cycles):
            t = env.time
            f, tq, wrench = self._feed(controller, t, states)
            peak_f, peak_t = max(peak_f, f), max(peak_t, tq)
            if over_at is None and (f > guard.force_limit_n or tq > guard.torque_limit_nm):
                over_at = t - t_start
                over_contacts = self._over_limit_contacts(wrench, guard.force_limit_n, guard.torque_limit_nm)
            # The runner is fed the cycles the next plan's window can pick from. A plan comes at
            # least replan_period after the last one (``due``) and its window reaches back
            # ``reach``, so a cycle earlier than last_stamp + replan_period − reach can never be
            # picked: feeding it (~110 µs, 100 times a sim second) would change nothing. The
            # samples the window picks, hence the policy's inputs, are those of every-cycle
            # feeding (test: the same episodes bit for bit).
            if observe is not None and (
                reach is None or last_stamp is None or t >= last_stamp + cfg.replan_period - reach - self._cycle
            ):
                observe(env)
            obs: dict[str, np.ndarray] | None = None
            due = last_stamp is None or t - last_stamp >= cfg.replan_period - 1e-9
            if pending is None and latched_at is None and due and t >= retry_at - 1e-9:
                obs = env.observation(images=self._images)
                t0 = time.perf_counter()
                try:
                    planned = policy.plan(obs)
                    latency = time.perf_counter() - t0
                    actions, info = planned if isinstance(planned, tuple) else (planned, {})
                    actions = np.asarray(actions, dtype=float)
                    stamp = float(info.get("stamp", float(obs["time"])))
                    # float32: what the message carries. Actions that make no valid chunk (NaN, a
                    # wrong width) are a refused plan, as in policy_node: nothing is published.
                    data = ActionChunkData(round(stamp * 1e9), cfg.action_dt, actions.astype(np.float32), self.channel_names)
                except ValueError as exc:  # a refused plan (stale observations, bad output)
                    # policy_node logs it and tries again on its next check, 0.05 s later.
                    plan_errors += 1
                    refusals.append(f"t={t - t_start:.2f} s: plan refused: {exc}")
                    retry_at = t + PLAN_RETRY_PERIOD
                    planned = None
                if planned is not None:
                    last_stamp = stamp
                    latencies.append(latency)
                    if "router_weights" in info:
                        router.append(np.asarray(info["router_weights"]))
                        experts = tuple(info.get("expert_names", ()))
                    if cfg.fixed_latency_s is not None:
                        latency = cfg.fixed_latency_s
                    latencies[-1] = latency
                    release = t if cfg.zero_latency else t + latency
                    pending = _Chunk(data, actions, obs["base_pose"], release)
            if pending is not None and t >= pending.release - 1e-9:
                reason = controller.submit_chunk(pending.data, t)
                chunks += 1
                chunk_times.append((pending.data.stamp - t_start, t - t_start))
                if reason:
                    refused += 1
                    refusals.append(f"t={t - t_start:.2f} s: {reason}")
                else:
                    executing = pending
                pending = None
            if cycle % cycles_per_step == 0 and cycle > 0 and finished is not None:
                obs = obs if obs is not None else env.observation(images=self._images)
                if finished(obs):
                    break
            if steps is not None and cycle % cycles_per_step == 0:
                self._record(steps, obs, executing, t, wrench)
            out = controller.step(t)
            if latched_at is None and out.status.mode == LATCHED:
                latched_at = t - t_start
                guard_reason = out.status.reason
            commands.append(JointCommand(out.velocity.copy(), out.gripper.copy()) if out.command_valid else None)
            # in transit for command_delay_s; before the first arrives the simulator has none
            env.step(commands.popleft() if len(commands) > self._command_delay_cycles else None, duration=self._cycle)
            base_now = env.base_pose()[:2, 3]
            travel += float(np.linalg.norm(base_now - base_prev))
            base_prev = base_now.copy()
            if (cycle + 1) % cycles_per_check == 0 and env.success():
                success = True
                if cfg.stop_on_success:
                    break
            if env.time >= t_end - 1e-9:
                break
        if not success:
            success = env.success()
        return EpisodeResult(
            seed=int(seed), success=bool(success), duration_s=env.time - t_start, guard_latched=latched_at is not None,
            guard_latch_time_s=latched_at, guard_reason=guard_reason, first_over_limit_s=over_at, peak_wrist_force_n=peak_f,
            peak_wrist_torque_nm=peak_t, base_travel_m=travel,
            base_displacement_m=float(np.linalg.norm(base_prev - base_first)), chunks=chunks, chunks_refused=refused,
            plans_refused=plan_errors, refusals=refusals, mean_latency_s=float(np.mean(latencies)) if latencies else 0.0,
            wall_s=time.perf_counter() - wall0, cpu_s=time.process_time() - cpu0,
            first_over_limit_contacts=over_contacts, chunk_times=chunk_times, router_weights=router, expert_names=experts, steps=steps,
        )  # fmt: skip

    def _record(
        self,
        steps: dict[str, list[np.ndarray]],
        obs: dict[str, np.ndarray] | None,
        chunk: _Chunk | None,
        t: float,
        wrench: np.ndarray,
    ) -> None:
        """One action step: the observation at t and the action the controller has for t."""
        if chunk is None:
            return  # nothing commanded yet (the first chunk is still in inference)
        i = min(max(round((t - chunk.data.stamp) / chunk.data.dt), 0), chunk.actions.shape[0] - 1)
        if obs is None:
            obs = self.env.observation(images=self._images)
        for key, value in obs.items():
            if key in RECORDED_KEYS or key.startswith("objects/") or key.startswith("images/"):
                steps.setdefault(key, []).append(np.asarray(value))
        steps.setdefault("action", []).append(transform_actions(chunk.actions[i], chunk.base_at_stamp))
        steps.setdefault("wrench", []).append(wrench.copy())
