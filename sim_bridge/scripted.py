"""Scripted demonstrations in the spirit of DexMimicGen.

A task's plan is a list of phases; a phase is resolved when it starts, from the objects' poses
at that moment (waypoints are given in object frames and mapped to the world then), into
waypoints: per arm an EE target (world 4x4, or None to hold the current target in the base
frame), gripper commands, a duration, and optionally a forward drive of the base.

Execution at the action rate (dt = 0.2 s): within a waypoint the EE targets follow a minimum-jerk
profile s(τ) = 10τ³ - 15τ⁴ + 6τ⁵ from the previous target (position linearly in s, rotation by
R(s) = R₀ exp(s log(R₀ᵀ R₁))). At action step k the observation is recorded at t_k and the action
is the EE target for t_k (absolute, odometry frame, canonical 20-D layout) — the controller's
convention: action i of a chunk stamped t is the target for t + i·dt. Between t_k and t_{k+1} a
tracker at ``control_hz`` interpolates linearly from action k to action k+1 — what the 100 Hz
controller does — and turns it into arm joint velocities
with damped least squares (`sim_bridge.ik`) and wheel velocities from the base's planned
forward motion (x_plan(s) = D·s, v = D·ṡ, plus feedback on the odometry error).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np

from mof_core import robot_model as rm
from sim_bridge.actuation import JointCommand
from sim_bridge.ik import DampedLeastSquaresIK, rotation_exp, rotation_log
from sim_bridge.sim_env import SimEnv, invert_pose

ACTION_DT = 0.2
ACTION_DIM = 20


@dataclass(frozen=True)
class Waypoint:
    """One keyframe: where each tool centre should be after ``duration`` seconds."""

    duration: float
    left: np.ndarray | None = None
    right: np.ndarray | None = None
    gripper: tuple[float, float] | None = None
    base_forward: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.duration) and self.duration >= ACTION_DT - 1e-9):
            raise ValueError(f"Waypoint.duration must be >= {ACTION_DT} s, got {self.duration}")
        for name in ("left", "right"):
            t = getattr(self, name)
            if t is not None and (np.shape(t) != (4, 4) or not np.all(np.isfinite(t))):
                raise ValueError(f"Waypoint.{name} must be a finite 4x4 pose")


Phase = Callable[[SimEnv], list[Waypoint]]


def min_jerk(tau: float) -> float:
    tau = float(np.clip(tau, 0.0, 1.0))
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


def min_jerk_rate(tau: float) -> float:
    """ds/dτ of min_jerk."""
    tau = float(np.clip(tau, 0.0, 1.0))
    return 30 * tau**2 - 60 * tau**3 + 30 * tau**4


def interpolate_pose(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """Geodesic interpolation on SE(3) split as R³ × SO(3): p = (1-s)a + s b, R = R_a exp(s log(R_aᵀR_b))."""
    out = np.eye(4)
    out[:3, 3] = (1 - s) * a[:3, 3] + s * b[:3, 3]
    rel = rotation_log(a[:3, :3].T @ b[:3, :3])
    out[:3, :3] = a[:3, :3] @ rotation_exp(s * rel)
    return out


def pose_to_action_channels(t: np.ndarray) -> np.ndarray:
    """[p, c¹, c²] (9,) of a 4x4 pose: the column-6D layout."""
    return np.concatenate([t[:3, 3], t[:3, 0], t[:3, 1]])


def make_action(left: np.ndarray, right: np.ndarray, gripper: tuple[float, float]) -> np.ndarray:
    """The 20-D canonical action: left p,c¹,c²; right p,c¹,c²; left g; right g."""
    return np.concatenate([pose_to_action_channels(left), pose_to_action_channels(right), np.asarray(gripper, float)])


def planar_offset(forward: float) -> np.ndarray:
    return np.array([[1, 0, 0, forward], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)


@dataclass
class EpisodeRecord:
    """One demonstration, in the episode-store layout (arrays over the T action steps)."""

    seed: int
    success: bool
    steps: dict[str, list[np.ndarray]]

    def arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for key, values in self.steps.items():
            arr = np.stack(values)
            out[key] = arr if key.startswith("images/") else arr.astype(np.float32)
        return out

    @property
    def length(self) -> int:
        return len(self.steps["action"])


class ScriptedDemo:
    """Runs a task's scripted plan in a SimEnv and records it at the action rate."""

    def __init__(self, env: SimEnv, control_hz: float = 50.0, ik_gain: float = 5.0) -> None:
        if not 5.0 <= control_hz <= 500.0:
            raise ValueError(f"control_hz must be within 5..500, got {control_hz}")
        self.env = env
        self.control_hz = float(control_hz)
        model = env.model
        arm_joints = rm.LEFT_ARM_JOINTS + rm.RIGHT_ARM_JOINTS
        self.arm_dofs = [int(model.joint(j).dofadr[0]) for j in arm_joints]
        self.ik = DampedLeastSquaresIK(model, ["left_ee", "right_ee"], self.arm_dofs, gain=ik_gain)
        # The base's free joint: it moves on its own (wheels) while the arms track.
        free = int(model.joint(rm.MJCF_FREE_JOINT).dofadr[0])
        self.base_dofs = list(range(free, free + 6))
        names = rm.COMMAND_JOINTS[: len(rm.ACTUATED_JOINTS) + len(rm.WHEEL_JOINTS)]
        self._vel_index = np.array([names.index(j) for j in arm_joints])
        self._wheel_index = np.array([names.index(j) for j in rm.WHEEL_JOINTS])

    def _command(self, arm_velocity: np.ndarray, forward_velocity: float, gripper: tuple[float, float]) -> JointCommand:
        v = np.zeros(len(rm.ACTUATED_JOINTS) + len(rm.WHEEL_JOINTS))
        v[self._vel_index] = arm_velocity
        v[self._wheel_index] = rm.wheel_velocities(forward_velocity, 0.0)
        return JointCommand(v, np.asarray(gripper, dtype=float))

    def run(self, seed: int, record: bool = True, images: bool = True) -> EpisodeRecord:
        env = self.env
        env.reset(seed)
        task = env.task
        gripper = cast("tuple[float, float]", tuple(float(g) for g in task.initial_gripper))
        targets = {"left": env.ee_pose_world("left"), "right": env.ee_pose_world("right")}
        steps: dict[str, list[np.ndarray]] = {}
        base_start_world = env.base_pose()
        ticks = round(ACTION_DT * self.control_hz)
        tick_dt = ACTION_DT / ticks
        for phase in task.phases(env):
            for wp in phase(env):
                n = max(1, round(wp.duration / ACTION_DT))
                start = dict(targets)
                base_at_start = env.base_pose()
                in_base = {side: invert_pose(base_at_start) @ start[side] for side in ("left", "right")}
                goal = {"left": wp.left, "right": wp.right}
                grip = gripper if wp.gripper is None else cast("tuple[float, float]", tuple(float(g) for g in wp.gripper))
                base_start_world = base_at_start
                for k in range(1, n + 1):
                    s = min_jerk(k / n)
                    base_plan = base_start_world @ planar_offset(wp.base_forward * s)
                    new_targets = {}
                    for side in ("left", "right"):
                        side_goal = goal[side]
                        if side_goal is None:
                            new_targets[side] = base_plan @ in_base[side]
                        else:
                            new_targets[side] = interpolate_pose(start[side], side_goal, s)
                    if record:
                        obs = env.observation(images=images)
                        for key in ("ee_left", "ee_right", "gripper", "base_pose", "joint_pos"):
                            steps.setdefault(key, []).append(obs[key])
                        for key, value in obs.items():
                            if key.startswith("images/"):
                                steps.setdefault(key, []).append(value)
                        # The action of step k is the target for t_k; the tracker moves on
                        # from it to the next one (new_targets, the action of step k+1).
                        steps.setdefault("action", []).append(make_action(targets["left"], targets["right"], grip))
                    self._track(targets, new_targets, grip, ticks, tick_dt, wp, k, n, base_start_world)
                    targets = new_targets
                gripper = grip
        success = env.success()
        return EpisodeRecord(seed=int(seed), success=bool(success), steps=steps)

    def _track(
        self,
        prev: dict[str, np.ndarray],
        new: dict[str, np.ndarray],
        grip: tuple[float, float],
        ticks: int,
        tick_dt: float,
        wp: Waypoint,
        k: int,
        n: int,
        base_start_world: np.ndarray,
    ) -> None:
        env = self.env
        segment = n * ACTION_DT  # the waypoint's duration, rounded to whole action steps
        ff = {}
        for side in ("left", "right"):
            dp = (new[side][:3, 3] - prev[side][:3, 3]) / ACTION_DT
            dr = rotation_log(new[side][:3, :3] @ prev[side][:3, :3].T) / ACTION_DT
            ff[f"{side}_ee"] = np.concatenate([dp, dr])
        for i in range(1, ticks + 1):
            a = i / ticks
            tgt = {f"{side}_ee": interpolate_pose(prev[side], new[side], a) for side in ("left", "right")}
            qd = self.ik.velocity(env.data, tgt, ff, other_dofs=self.base_dofs)
            forward = 0.0
            if wp.base_forward != 0.0:
                tau = ((k - 1) + a) / n
                v_plan = wp.base_forward * min_jerk_rate(tau) / segment
                x_plan = wp.base_forward * min_jerk(tau)
                progress = (invert_pose(base_start_world) @ env.base_pose())[0, 3]
                forward = v_plan + 2.0 * (x_plan - progress)
            env.step(self._command(qd, forward, grip), duration=tick_dt)


def hold_phase(duration: float, gripper: tuple[float, float] | None = None) -> Phase:
    def phase(env: SimEnv) -> list[Waypoint]:
        return [Waypoint(duration, None, None, gripper)]

    return phase
