"""Scripted demonstrations in the spirit of DexMimicGen, executed open loop by their own tracker.

A task's plan (`Task.phases`, the language in `sim_bridge.tasks.plan`) is unrolled on the action
grid (dt = 0.2 s) by the same `sim_bridge.scripted_policy.ScriptCursor` that `ScriptedPolicy`
serves to the controller, with the SimEnv as its `WorldView`: each phase is resolved from the
objects' poses on the step it starts. At action step k the observation is recorded at t_k and
the action is the EE target for t_k (absolute, odometry frame, `ActionLayout.bimanual()`) — the
controller's convention: action i of a chunk stamped t is the target for t + i·dt. Between t_k
and t_{k+1} a tracker at ``control_hz`` interpolates from target k to target k+1
(`mof_core.control.interpolation.interpolate_pose`, what the 100 Hz controller does) and turns
it into arm joint velocities with damped least squares (`sim_bridge.ik`) and wheel velocities
from the planned base motion (feed-forward dx_plan/dt plus 2 s⁻¹ feedback on the base-frame
x error to the planned base pose).

The peak wrist force over every tracker tick (‖f‖ of either hand's wrench, `HandWrench`) is part
of the record: a demonstration must not teach a collision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from mof_core import robot_model as rm
from mof_core.action_space import ActionLayout
from mof_core.control.base_drive import DifferentialDrive
from mof_core.control.interpolation import interpolate_pose
from sim_bridge.actuation import JointCommand
from sim_bridge.ik import DampedLeastSquaresIK
from sim_bridge.scripted_policy import PlannedTarget, ScriptCursor, encode_action
from sim_bridge.sim_env import SimEnv, invert_pose
from sim_bridge.tasks.plan import ACTION_DT, Phase, Waypoint, hold_phase, min_jerk, planar_offset

ACTION_DIM = 20
_DRIVE = DifferentialDrive.rby1()

__all__ = [
    "ACTION_DIM",
    "ACTION_DT",
    "EpisodeRecord",
    "Phase",
    "ScriptedDemo",
    "Waypoint",
    "hold_phase",
    "interpolate_pose",
    "make_action",
    "min_jerk",
    "planar_offset",
]

#: Observation keys a demonstration records (plus every ``objects/`` and ``images/`` key).
RECORDED_KEYS = ("ee_left", "ee_right", "gripper", "base_pose", "joint_pos")


def make_action(left: np.ndarray, right: np.ndarray, gripper: tuple[float, float]) -> np.ndarray:
    """The canonical 20-D action (`ActionLayout.bimanual()`) of two tool-centre targets."""
    return encode_action(ActionLayout.bimanual(), left, right, gripper)


@dataclass
class EpisodeRecord:
    """One demonstration, in the episode-store layout (arrays over the T action steps)."""

    seed: int
    success: bool
    steps: dict[str, list[np.ndarray]]
    #: Largest ‖f‖ (N) of either wrist's force over every tracker tick of the episode.
    peak_wrist_force: float = 0.0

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
        v[self._wheel_index] = _DRIVE.wheel_velocities(forward_velocity, 0.0)
        return JointCommand(v, np.asarray(gripper, dtype=float))

    def run(self, seed: int, record: bool = True, images: bool = True) -> EpisodeRecord:
        env = self.env
        env.reset(seed)
        cursor = ScriptCursor(env.task)
        cursor.start(env)
        steps: dict[str, list[np.ndarray]] = {}
        ticks = round(ACTION_DT * self.control_hz)
        tick_dt = ACTION_DT / ticks
        peak = self._peak_force()
        k = 0
        while True:
            now, nxt = cursor.targets(env, k, 2)
            if cursor.finished(k):
                break
            if record:
                obs = env.observation(images=images)
                for key, value in obs.items():
                    if key in RECORDED_KEYS or key.startswith(("objects/", "images/")):
                        steps.setdefault(key, []).append(value)
                # The action of step k is the target for t_k; the tracker moves on from it to
                # the next one (the action of step k+1) under the gripper commands of step k.
                steps.setdefault("action", []).append(make_action(now.left, now.right, now.gripper))
            peak = max(peak, self._track(now, nxt, ticks, tick_dt))
            k += 1
        return EpisodeRecord(seed=int(seed), success=env.success(), steps=steps, peak_wrist_force=peak)

    def _peak_force(self) -> float:
        return max(float(np.linalg.norm(self.env.wrench.compute(self.env.data, s)[0])) for s in ("left", "right"))

    def _track(self, prev: PlannedTarget, new: PlannedTarget, ticks: int, tick_dt: float) -> float:
        """Track from ``prev`` to ``new`` over one action period; returns the peak wrist force."""
        env = self.env
        ff = {}
        for side in ("left", "right"):
            start, end = prev.pose(side), new.pose(side)
            dp = (end[:3, 3] - start[:3, 3]) / ACTION_DT
            dr = pin.log3(end[:3, :3] @ start[:3, :3].T) / ACTION_DT
            ff[f"{side}_ee"] = np.concatenate([dp, dr])
        base_step = (invert_pose(prev.base) @ new.base)[0, 3]
        peak = 0.0
        for i in range(1, ticks + 1):
            a = i / ticks
            tgt = {f"{side}_ee": interpolate_pose(prev.pose(side), new.pose(side), a) for side in ("left", "right")}
            qd = self.ik.velocity(env.data, tgt, ff, other_dofs=self.base_dofs)
            forward = 0.0
            if base_step != 0.0:
                planned = prev.base @ planar_offset(a * base_step)
                error = (invert_pose(env.base_pose()) @ planned)[0, 3]
                forward = base_step / ACTION_DT + 2.0 * error
            env.step(self._command(qd, forward, prev.gripper), duration=tick_dt)
            peak = max(peak, self._peak_force())
        return peak
