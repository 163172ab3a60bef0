"""Shared pieces of the controller tests: a kinematic RB-Y1 that integrates the commands exactly,
and chunk construction from end-effector poses."""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import numpy as np
import pinocchio as pin

from mof_core import robot_model as rm
from mof_core.action_space import ActionLayout
from mof_core.control.chunk import ActionChunkData
from mof_core.control.controller import ControlOutput, WholeBodyController

STATE_JOINTS: tuple[str, ...] = rm.ACTUATED_JOINTS + rm.WHEEL_JOINTS


@lru_cache(maxsize=1)
def pinocchio_model() -> pin.Model:
    return rm.build_pinocchio_model()


def home_positions() -> np.ndarray:
    """Joint positions in STATE_JOINTS order at robot_model.HOME_POSITIONS (wheels 0)."""
    return np.array([rm.HOME_POSITIONS.get(n, 0.0) for n in STATE_JOINTS])


def planar_pose(x: float, y: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = x, y
    return T


def full_configuration(model: pin.Model, joints: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Pinocchio q from STATE_JOINTS positions and a 4×4 base pose."""
    q = pin.neutral(model)
    q[:3] = base[:3, 3]
    q[3:7] = pin.Quaternion(base[:3, :3]).coeffs()
    for name, value in zip(STATE_JOINTS, joints):
        q[model.joints[model.getJointId(name)].idx_q] = value
    return q


def ee_poses(model: pin.Model, joints: np.ndarray, base: np.ndarray | None = None) -> list[np.ndarray]:
    """[left, right] 4×4 tool-centre poses in the frame of ``base`` (identity: the base frame)."""
    data = model.createData()
    q = full_configuration(model, joints, np.eye(4) if base is None else base)
    pin.framesForwardKinematics(model, data, q)
    return [data.oMf[model.getFrameId(f"{side}_ee")].homogeneous.copy() for side in ("left", "right")]


class KinematicRobot:
    """Integrates joint velocities and the differential-drive base exactly (no dynamics)."""

    def __init__(self, controller: WholeBodyController, joints: np.ndarray | None = None) -> None:
        self.controller = controller
        self.joints = home_positions() if joints is None else np.array(joints, dtype=float)
        self.base = np.eye(4)
        self.force = np.zeros((2, 3))
        self.torque = np.zeros((2, 3))

    def feed(self, t: float) -> None:
        c = self.controller
        c.set_joint_state(t, STATE_JOINTS, self.joints)
        c.set_odom(t, self.base)
        for k, side in enumerate(("left", "right")):
            c.set_wrench(side, t, self.force[k], self.torque[k])

    def apply(self, out: ControlOutput, dt: float) -> None:
        n = len(rm.ACTUATED_JOINTS)
        self.joints[:n] += dt * out.velocity[:n]
        self.joints[n:] += dt * out.velocity[n:]
        drive = self.controller.ik.drive
        v, w = drive.base_velocity(float(out.velocity[n]), float(out.velocity[n + 1]))
        twist = np.zeros(6)
        twist[:] = drive.twist_matrix @ np.array([v, w])
        self.base = self.base @ pin.exp6(pin.Motion(twist * dt)).homogeneous

    def run(self, t0: float, steps: int, dt: float, on_step: Callable[[float, ControlOutput], None] | None = None) -> float:
        t = t0
        for _ in range(steps):
            t += dt
            self.feed(t)
            out = self.controller.step(t)
            if on_step is not None:
                on_step(t, out)
            self.apply(out, dt)
        return t


def chunk_from_poses(
    stamp: float,
    poses: Callable[[int], tuple[np.ndarray, np.ndarray]],
    horizon: int = 16,
    dt: float = 0.2,
    grippers: tuple[float, float] = (0.0, 0.0),
    look_at: np.ndarray | None = None,
) -> ActionChunkData:
    """A chunk whose step i holds poses(i) = (left, right) 4×4 in the base frame at ``stamp``."""
    layout = ActionLayout.real() if look_at is not None else ActionLayout.bimanual()
    actions = np.zeros((horizon, layout.dim))
    for i in range(horizon):
        for side, T in zip(("left", "right"), poses(i)):
            arm = layout.arm(side)
            actions[i, arm.position] = T[:3, 3]
            actions[i, arm.rot_col1] = T[:3, 0]
            actions[i, arm.rot_col2] = T[:3, 1]
            actions[i, arm.gripper.start] = grippers[0] if side == "left" else grippers[1]
        if look_at is not None:
            actions[i, layout.points[0].position] = look_at
    return ActionChunkData(round(stamp * 1e9), dt, actions.astype(np.float32), layout.channel_names)


def translated(T: np.ndarray, offset: np.ndarray) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += offset
    return out
