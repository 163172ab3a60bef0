"""The policy node's core, without ROS: observations in, planned action chunks out.

`PolicyRunner` owns the loaded policy, the observation history (`mof_core.obs_history`) and the
forward kinematics (`mof_core.proprio`). A node feeds it converted sensor samples and asks, on its
timer, whether a chunk is due; `plan` builds the aligned observation window, runs the policy and
returns a `PlannedChunk` (actions, the stamp of the newest observation used, router weights).

Replanning: a chunk is due when none was planned since the last reset, or when the robot's
(sim) clock has advanced by ``replan_period`` past the stamp of the last chunk,

    due ⇔ t_last is None  ∨  now − t_last ≥ replan_period  ∨  now < t_last,

so chunks are ``replan_period`` apart in the robot's time however long inference takes; the
controller executes the first ``replan_period / dt`` actions of each. ``now < t_last`` means the
clock jumped back (a sim reset rewinds sim time): a chunk is due at once. `reset` starts a new
episode: the history is cleared and a chunk planned from older observations is dropped (an epoch
counter tells `plan`'s result from before and after).

A policy with an episode state of its own (a planner's plan cursor: ``reset_episode``) is reset
by `plan`, on the planning thread, at the first plan of a new epoch (after `reset` or a rewind),
never by `reset` itself: `reset` runs on the node's executor while a plan may be running on the
worker, and a planner reset in the middle of that plan would restart its cursor from the
pre-reset observation that plan is using (the new episode's chunks then continue a script
started before the reset) or leave it half reset.

A clock that jumps back is a new episode too, whether or not anyone calls `reset`: the sim
rewinds its clock at the reset, and the supervisor's ``/mof/reset`` comes only after it (seconds
later, on a loaded machine), so a chunk whose inference straddles the rewind, planned from the
old episode's observations and stamped on the old clock, would otherwise carry the current epoch
and be published "10 s in the future" for the controller. So `accept` takes the clock at
publication time ``now``: a clock that went back since the last look starts a new epoch, and a chunk is dropped when its epoch is not the current one
or its stamp lies ahead of the clock by more than ``future_tolerance`` (planned on a clock from
before a rewind, however the rewind was seen):

    accept(chunk, now) ⇔ chunk.epoch = epoch(now)  ∧  chunk.stamp ≤ now + future_tolerance.

Objects. A checkpoint whose config names ``objects`` gets them from one more stream, ``objects``
(`add_objects`: the poses of every named object in the base frame at the stamp, as a pose
estimator, motion capture or the simulator publishes them), aligned, padded and refused for
staleness by the same rules as every other stream; ``objects/<name>`` of the window is that
object's (T_obs, 4, 4) history. A policy without objects ignores the stream.

A planner that is not a learned policy (the scripted demonstrator through
`mof_core.planner_policy.PlannerPolicy`) runs through the same runner: its chunks have mode
``"scripted"`` and no router weights, and it may ask for ``time`` (the stamp of each observation
step in seconds).

Every way a chunk can be refused raises a `ValueError` subclass naming the reason; nothing is
published then.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mof_core.control.chunk import ActionChunkData
from mof_core.obs_history import (
    ObservationError,
    ObservationHistory,
    ObservationHistoryConfig,
    ObservationWindow,
)
from mof_core.proprio import REQUIRED_JOINTS, ProprioceptionModel
from mof_core.rigid import all_finite, is_rotation

#: observation keys computed from /joint_states and /odom.
LOWDIM_KEYS = ("ee_left", "ee_right", "gripper", "base_pose", "joint_pos")
JOINT_STREAM = "joint_states"
ODOM_STREAM = "odom"
OBJECT_STREAM = "objects"
IMAGE_PREFIX = "images/"
POINTS_PREFIX = "points/"
OBJECT_PREFIX = "objects/"
#: the observation step's stamp in seconds (for planners that follow a clock, not for learned policies).
TIME_KEY = "time"
#: the mode of chunks from a planner without a router (`PlannedChunk.router_per_step` is empty).
SCRIPTED_MODE = "scripted"
#: the frame object poses must be given in (the frame of ee_left / ee_right and of the store).
OBJECT_FRAME = "base"
#: largest |RᵀR − I| of an object pose's rotation (estimators and motion capture round their output)
OBJECT_ROTATION_TOLERANCE = 1e-5


class CheckpointMismatchError(ValueError):
    """The checkpoint does not fit this runner (layout, observation keys, horizon, dt)."""


class PolicyOutputError(ValueError):
    """The policy returned something that is not a valid chunk (shape, non-finite, weights)."""


@dataclass(frozen=True)
class RunnerConfig:
    """Timing of the loop (seconds). ``replan_period`` must not exceed the chunk's duration."""

    action_dt: float = 0.2
    replan_period: float = 1.6
    max_obs_age: float = 0.5
    obs_tolerance: float | None = None
    #: a chunk stamped further than this ahead of the clock at publication is dropped (s): it was
    #: planned on a clock from before a rewind. A live chunk's stamp is an observation time, at
    #: most the window's tolerance (dt/2) ahead of the clock; the controller refuses 0.5 s ahead.
    future_tolerance: float = 0.25
    #: the frame experts' weights' dtype at inference: "fp32" or "bf16" (weights stored once in
    #: bf16, the denoising state and the frame maps fp32: `MoFPolicy.set_inference_dtype`)
    dtype: str = "fp32"

    def __post_init__(self) -> None:
        if self.dtype not in ("fp32", "bf16"):
            raise ValueError(f"dtype must be 'fp32' or 'bf16', got {self.dtype!r}")
        if not self.action_dt > 0:
            raise ValueError(f"action_dt must be > 0 s, got {self.action_dt}")
        if not self.future_tolerance >= 0:
            raise ValueError(f"future_tolerance must be >= 0 s, got {self.future_tolerance}")
        if not self.replan_period > 0:
            raise ValueError(f"replan_period must be > 0 s, got {self.replan_period}")
        if not self.max_obs_age > 0:
            raise ValueError(f"max_obs_age must be > 0 s, got {self.max_obs_age}")


@dataclass(frozen=True)
class PlannedChunk:
    """One plan: the chunk (``data``: actions (horizon, action_dim) in the base frame, stamped at
    the newest observation it used) and what the policy reported with it."""

    data: ActionChunkData
    router_per_step: np.ndarray
    expert_names: tuple[str, ...]
    mode: str
    latency_s: float
    epoch: int


def _policy_attr(policy: Any, name: str) -> Any:
    config = getattr(policy, "config", None)
    if config is None or not hasattr(config, name):
        raise CheckpointMismatchError(f"checkpoint policy has no config.{name}")
    return getattr(config, name)


class PolicyRunner:
    """See the module doc. Thread-safe: `add_*` run on the node's executor, `plan` on a worker."""

    def __init__(
        self,
        policy: Any,
        config: RunnerConfig | None = None,
        proprio: ProprioceptionModel | None = None,
        expected_channels: Sequence[str] | None = None,
    ) -> None:
        from mof_core.data.store import layout_channel_names

        self.config = config or RunnerConfig()
        self.policy = policy
        layout = getattr(policy, "layout", None)
        if layout is None:
            raise CheckpointMismatchError("checkpoint policy has no action layout")
        self.channel_names = tuple(layout_channel_names(layout))
        if len(self.channel_names) != layout.dim:
            raise CheckpointMismatchError(f"layout names {len(self.channel_names)} channels for dim {layout.dim}")
        if expected_channels is not None and tuple(expected_channels) != self.channel_names:
            raise CheckpointMismatchError(
                f"checkpoint action layout {list(self.channel_names)} does not fit the expected layout "
                f"{list(expected_channels)}"
            )
        if hasattr(policy, "set_inference_dtype"):  # a learned policy (a scripted one has no weights)
            from mof_core.policy.inference import parse_dtype

            policy.set_inference_dtype(parse_dtype(self.config.dtype))
        self.horizon = int(_policy_attr(policy, "horizon"))
        self.n_obs_steps = int(_policy_attr(policy, "n_obs_steps"))
        self.obs_keys = tuple(_policy_attr(policy, "obs_keys"))
        self.objects = tuple(str(o) for o in (getattr(policy.config, "objects", ()) or ()))
        provided = (*LOWDIM_KEYS, TIME_KEY, *(OBJECT_PREFIX + o for o in self.objects))
        unknown = [k for k in self.obs_keys
                   if k not in provided and not k.startswith(IMAGE_PREFIX) and not k.startswith(POINTS_PREFIX)]
        if unknown:
            raise CheckpointMismatchError(f"checkpoint needs observation keys this node cannot provide: {unknown}")
        ckpt_dt = getattr(policy.config, "action_dt", None)
        if ckpt_dt is not None and abs(float(ckpt_dt) - self.config.action_dt) > 1e-9:
            raise CheckpointMismatchError(
                f"checkpoint was trained with action dt {ckpt_dt} s but the node runs with {self.config.action_dt} s"
            )
        if self.config.replan_period > self.horizon * self.config.action_dt + 1e-9:
            raise CheckpointMismatchError(
                f"replan_period {self.config.replan_period} s exceeds the chunk duration "
                f"{self.horizon} x {self.config.action_dt} s"
            )
        self.cameras = tuple(k[len(IMAGE_PREFIX) :] for k in self.obs_keys if k.startswith(IMAGE_PREFIX))
        self.point_clouds = tuple(k[len(POINTS_PREFIX) :] for k in self.obs_keys if k.startswith(POINTS_PREFIX))
        pc_config = getattr(policy.config, "pointcloud", None)
        self.n_points = int(getattr(pc_config, "n_points", 512))
        self._point_rng = np.random.default_rng(0)
        streams = [JOINT_STREAM, ODOM_STREAM] + [IMAGE_PREFIX + c for c in self.cameras]
        streams += [POINTS_PREFIX + c for c in self.point_clouds]
        if self.objects:
            streams.append(OBJECT_STREAM)
        self.history = ObservationHistory(
            streams,
            ObservationHistoryConfig(
                n_obs_steps=self.n_obs_steps, dt_obs=self.config.action_dt, tolerance=self.config.obs_tolerance,
                max_age=self.config.max_obs_age,
                buffer_duration=max(2.0, self.n_obs_steps * self.config.action_dt + 1.0),
            ),
        )
        self.proprio = proprio or ProprioceptionModel()
        self._lock = threading.Lock()
        #: (joint names of the last joint state, the indices of `REQUIRED_JOINTS` among them)
        self._joint_lookup: tuple[tuple[str, ...], np.ndarray] = ((), np.zeros(0, dtype=int))
        self._epoch = 0
        #: the epoch the policy's episode state belongs to (only `plan`'s thread reads or sets it)
        self._policy_epoch = 0
        self._last_stamp_ns: int | None = None
        #: the newest clock reading seen by `note_clock` (a smaller one is a rewind)
        self._clock_ns: int | None = None

    # ---------------------------------------------------------------- inputs (executor thread)
    def add_joint_state(self, stamp_ns: int, names: Sequence[str], positions: np.ndarray) -> None:
        """Joint positions by name; only `REQUIRED_JOINTS` are kept (in that order)."""
        names = tuple(names)
        known, picks = self._joint_lookup  # one attribute, read and replaced whole (callback threads)
        if names != known:  # a publisher keeps its order: the joints are looked up once per order
            index = {n: i for i, n in enumerate(names)}
            missing = [n for n in REQUIRED_JOINTS if n not in index]
            if missing:
                raise ObservationError(f"joint state lacks joints {missing}")
            picks = np.array([index[n] for n in REQUIRED_JOINTS])
            self._joint_lookup = (names, picks)
        values = np.asarray(positions, dtype=np.float64)[picks]
        with self._lock:
            self.history.add(JOINT_STREAM, stamp_ns, values)

    def add_base_pose(self, stamp_ns: int, pose: np.ndarray) -> None:
        with self._lock:
            self.history.add(ODOM_STREAM, stamp_ns, np.asarray(pose, dtype=np.float64))

    def add_image(self, camera: str, stamp_ns: int, rgb: np.ndarray) -> None:
        if camera not in self.cameras:
            return  # a camera the policy does not use
        with self._lock:
            self.history.add(IMAGE_PREFIX + camera, stamp_ns, rgb)

    def add_points(self, camera: str, stamp_ns: int, xyz: np.ndarray, frame_id: str = "base") -> None:
        """A point cloud of ``camera`` in the base frame, resampled to the policy's ``n_points``.

        More points than needed: a uniformly random subset; fewer: drawn with replacement (the
        policy's point encoder is a set function, so repeats only re-weight).
        """
        if camera not in self.point_clouds:
            return
        if frame_id != "base":
            raise ObservationError(f"point cloud of {camera!r} is in frame {frame_id!r}; the policy needs 'base'")
        xyz = np.asarray(xyz, dtype=np.float32)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.shape[0] == 0:
            raise ObservationError(f"point cloud of {camera!r} must be (N > 0, 3), got {xyz.shape}")
        n = xyz.shape[0]
        idx = self._point_rng.choice(n, self.n_points, replace=n < self.n_points)
        with self._lock:
            self.history.add(POINTS_PREFIX + camera, stamp_ns, xyz[idx])

    def add_objects(self, stamp_ns: int, names: Sequence[str], poses: np.ndarray, frame_id: str = OBJECT_FRAME) -> None:
        """Object poses (K, 4, 4) by name, in the base frame at ``stamp_ns``; the policy's objects
        are kept (in its order), others ignored. Refused (ObservationError, nothing kept) when a
        policy object is missing, the frame is not the base frame, or a pose is not rigid."""
        if not self.objects:
            return  # a policy that does not observe objects
        if frame_id != OBJECT_FRAME:
            raise ObservationError(f"object poses are in frame {frame_id!r}; the policy needs {OBJECT_FRAME!r}")
        poses = np.asarray(poses, dtype=np.float64)
        names = list(names)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or poses.shape[0] != len(names):
            raise ObservationError(f"object poses must be ({len(names)}, 4, 4) for names {names}, got {poses.shape}")
        missing = [o for o in self.objects if o not in names]
        if missing:
            raise ObservationError(f"object poses lack {missing} (the policy observes {list(self.objects)}, got {names})")
        picked = poses[[names.index(o) for o in self.objects]]
        if not all_finite(picked) or not is_rotation(picked[:, :3, :3], OBJECT_ROTATION_TOLERANCE):
            raise ObservationError(f"object poses of {list(self.objects)} are not finite rigid transforms")
        with self._lock:
            self.history.add(OBJECT_STREAM, stamp_ns, picked)

    def reset(self) -> None:
        """New episode: forget the history and the last chunk; drop chunks planned before. A
        policy with its own episode state (a planner's cursor) is reset by the next `plan`
        (``reset_episode``, on the planning thread: module doc)."""
        with self._lock:
            self.history.clear()
            self._last_stamp_ns = None
            self._epoch += 1

    def note_clock(self, now_ns: int) -> bool:
        """Record the robot's clock; True when it went back since the last reading (a new epoch).

        The history is kept: samples of the new episode that arrived before the rewind was seen
        are valid, and each stream drops its older samples by itself when stamps go back
        (`ObservationHistory.add`); old samples still ahead of the clock refuse a window.
        """
        with self._lock:
            return self._note_clock(int(now_ns))

    def _note_clock(self, now_ns: int) -> bool:
        rewound = self._clock_ns is not None and now_ns < self._clock_ns
        if rewound:
            self._last_stamp_ns = None
            self._epoch += 1
        self._clock_ns = now_ns
        return rewound

    # ---------------------------------------------------------------- planning (worker thread)
    def due(self, now_ns: int) -> bool:
        """Whether a chunk is due at ``now_ns`` (see module doc); False while a stream has no data.

        Due when no chunk was planned since the reset, or ``replan_period`` has passed on the
        robot's clock since the last chunk's stamp, or the clock went back behind that stamp (a
        sim reset). A clock earlier than the one of the previous call starts a new epoch first
        (`note_clock`). A due chunk may still be refused by `plan` (stale observations): the node
        then tries again on its next check and logs why (throttled) instead of going quiet.
        """
        with self._lock:
            self._note_clock(int(now_ns))  # a rewind is a new episode (module doc)
            if any(self.history.newest_stamp_ns(s) is None for s in self.history.stream_names):
                return False
            last = self._last_stamp_ns
            if last is None or now_ns < last:
                return True
            return now_ns - last >= round(self.config.replan_period * 1e9)

    def window(self, now_ns: int) -> tuple[ObservationWindow, int]:
        with self._lock:
            return self.history.window(now_ns), self._epoch

    def observation(self, window: ObservationWindow) -> dict[str, np.ndarray]:
        """The policy's observation dict (batch dim 1) from an aligned window."""
        lowdim = self.proprio.observation(REQUIRED_JOINTS, window.streams[JOINT_STREAM], window.streams[ODOM_STREAM])
        obs: dict[str, np.ndarray] = {}
        for key in self.obs_keys:
            if key in LOWDIM_KEYS:
                value = lowdim[key]
            elif key == TIME_KEY:
                value = np.asarray(window.step_times_ns, dtype=np.float64) / 1e9
            elif key.startswith(OBJECT_PREFIX):
                k = self.objects.index(key[len(OBJECT_PREFIX):])
                value = window.streams[OBJECT_STREAM][:, k].astype(np.float32)
            else:
                value = window.streams[key]
            obs[key] = value[None]
        return obs

    def plan(self, now_ns: int) -> PlannedChunk:
        """Build the window at ``now_ns``, run the policy, validate and return the chunk."""
        import torch

        window, epoch = self.window(now_ns)
        if epoch != self._policy_epoch:  # the first plan of a new episode: its planner starts afresh
            reset_episode = getattr(self.policy, "reset_episode", None)
            if callable(reset_episode):
                reset_episode()
            self._policy_epoch = epoch
        obs = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in self.observation(window).items()}
        start = time.perf_counter()
        with torch.no_grad():
            out = self.policy.predict_action(obs)
        latency = time.perf_counter() - start
        actions, per_step, names, mode = self._check_output(out)
        chunk = PlannedChunk(
            data=ActionChunkData(window.stamp_ns, self.config.action_dt, actions, self.channel_names),
            router_per_step=per_step, expert_names=names, mode=mode, latency_s=latency, epoch=epoch,
        )
        return chunk

    def accept(self, chunk: PlannedChunk, now_ns: int | None = None) -> bool:
        """Record ``chunk`` as the last one, or False (drop it): see the module doc.

        ``now_ns``: the clock at publication (None: only the epoch is checked). Dropped when a
        reset happened since it was planned, when the clock went back since (a rewind), or when
        its stamp is ahead of ``now_ns`` by more than ``future_tolerance``.
        """
        with self._lock:
            if now_ns is not None:
                self._note_clock(int(now_ns))
            if chunk.epoch != self._epoch:
                return False
            if now_ns is not None and chunk.data.stamp_ns > int(now_ns) + round(self.config.future_tolerance * 1e9):
                return False
            self._last_stamp_ns = chunk.data.stamp_ns
            return True

    def _check_output(self, out: Any) -> tuple[np.ndarray, np.ndarray, tuple[str, ...], str]:
        actions = _to_numpy(getattr(out, "actions", None), "actions")
        mode = str(getattr(out, "mode", ""))
        raw_weights = getattr(out, "router_weights", None)
        weights = np.zeros((1, 0, 0)) if mode == SCRIPTED_MODE and raw_weights is None else _to_numpy(raw_weights, "router_weights")
        names = tuple(getattr(out, "expert_names", ()) or ())
        dim = len(self.channel_names)
        if actions.shape != (1, self.horizon, dim):
            raise PolicyOutputError(f"policy actions have shape {actions.shape}, expected (1, {self.horizon}, {dim})")
        if not np.all(np.isfinite(actions)):
            raise PolicyOutputError("policy actions contain NaN or inf")
        if mode == SCRIPTED_MODE:  # a planner: no router, nothing to report
            return actions[0].astype(np.float64), np.zeros((0, 0)), (), mode
        if weights.ndim != 3 or weights.shape[0] != 1 or weights.shape[2] != len(names) or not names:
            raise PolicyOutputError(
                f"router weights have shape {weights.shape}, expected (1, steps, {len(names)} experts {list(names)})"
            )
        if not np.all(np.isfinite(weights)) or np.any(np.abs(weights.sum(axis=2) - 1.0) > 1e-4):
            raise PolicyOutputError("router weights are not finite rows summing to 1")
        return actions[0].astype(np.float64), weights[0].astype(np.float64), names, mode


def _to_numpy(x: Any, what: str) -> np.ndarray:
    if x is None:
        raise PolicyOutputError(f"policy output has no {what}")
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)

