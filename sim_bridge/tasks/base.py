"""What a simulated task is: objects added to the robot's MjSpec, a seeded randomization, a
success check, the objects a policy observes and a scripted demonstration plan.

Objects: ``Task.objects`` names the bodies whose poses are the task's object state (a table is
among them when the robot must drive to it: a policy that sees only proprioception and objects
could not otherwise know how far to drive); ``Task.object_poses`` gives their 4x4 poses in the
world (= odometry) frame. A table's body sits at the centre of its top surface, so its pose says
where the surface is.

Seeds: training and demonstrations use `TRAIN_SEEDS`; evaluation uses the held-out
`EVAL_SEEDS`, which `mof demos` refuses, so no evaluated initial state is ever in a dataset.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import mujoco
import numpy as np

from sim_bridge.tasks.plan import ACTION_DT, Phase, Waypoint, WorldView

#: The mobile tasks' table: top size (x, y) and height of its top surface (m).
TABLE_SIZE = (0.6, 1.0)
TABLE_HEIGHT = 0.75
#: Peak base speed (m/s) of a scripted drive (the wheels allow 0.314).
DRIVE_SPEED = 0.22

TRAIN_SEEDS = range(0, 1_000_000)
EVAL_SEEDS = range(1_000_000, 1_010_000)


def is_eval_seed(seed: int) -> bool:
    return int(seed) in EVAL_SEEDS


def yaw_rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose(rot: np.ndarray | None = None, pos: np.ndarray | list[float] | None = None) -> np.ndarray:
    """A 4x4 homogeneous transform."""
    out = np.eye(4)
    if rot is not None:
        out[:3, :3] = rot
    if pos is not None:
        out[:3, 3] = pos
    return out


def invert_pose(t: np.ndarray) -> np.ndarray:
    """T⁻¹ of a rigid 4x4 transform: [Rᵀ, −Rᵀp]."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def body_pose(model: mujoco.MjModel, data: mujoco.MjData, body: str) -> np.ndarray:
    bid = model.body(body).id
    return pose(data.xmat[bid].reshape(3, 3), data.xpos[bid])


def set_free_body(model: mujoco.MjModel, data: mujoco.MjData, body: str, pos: np.ndarray, rot: np.ndarray) -> None:
    """Place a body with a free joint at (pos, rot) in the world, at rest."""
    jid = model.body(body).jntadr[0]
    if jid < 0 or model.jnt_type[jid] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"body {body} has no free joint")
    adr = model.jnt_qposadr[jid]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(rot, dtype=float).reshape(9))
    data.qpos[adr : adr + 3] = pos
    data.qpos[adr + 3 : adr + 7] = quat
    dof = model.jnt_dofadr[jid]
    data.qvel[dof : dof + 6] = 0.0


def set_finger_opening(model: mujoco.MjModel, data: mujoco.MjData, side: str, opening: float) -> None:
    """Place one hand's fingers ``opening`` m (per finger, 0 = closed) apart from closed."""
    prefix = {"left": "l", "right": "r"}[side]
    for joint in (f"gripper_finger_{prefix}1", f"gripper_finger_{prefix}2"):
        jid = model.joint(joint).id
        lo, hi = model.jnt_range[jid]
        data.qpos[model.jnt_qposadr[jid]] = -opening if abs(lo) > abs(hi) else opening


def site_pose_world(model: mujoco.MjModel, data: mujoco.MjData, site: str) -> np.ndarray:
    sid = model.site(site).id
    return pose(data.site_xmat[sid].reshape(3, 3), data.site_xpos[sid])


def bodies_in_contact(model: mujoco.MjModel, data: mujoco.MjData, a: frozenset[int], b: frozenset[int]) -> bool:
    """Whether any geom of a body in ``a`` touches a geom of a body in ``b``."""
    for i in range(data.ncon):
        c = data.contact[i]
        b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
        if (b1 in a and b2 in b) or (b1 in b and b2 in a):
            return True
    return False


def tilt_angle(rot: np.ndarray) -> float:
    """Angle (rad) between a body's z axis and the world's z axis."""
    return float(np.arccos(np.clip(rot[2, 2], -1.0, 1.0)))


def add_table(
    parent: mujoco.MjsBody, name: str, centre_xy: tuple[float, float], size_x: float, size_y: float, height: float,
    thickness: float = 0.04,
) -> mujoco.MjsBody:
    """A table under ``parent``: a body ``name`` at the centre of the top surface (z = height)
    holding the top slab (geom ``<name>_top``) and four legs that reach down to z = 0."""
    body = parent.add_body(name=name, pos=[centre_xy[0], centre_xy[1], height])
    body.add_geom(
        name=f"{name}_top", type=mujoco.mjtGeom.mjGEOM_BOX, size=[size_x / 2, size_y / 2, thickness / 2],
        pos=[0, 0, -thickness / 2], rgba=[0.55, 0.4, 0.25, 1.0], friction=[1.0, 0.005, 0.0001],
    )  # fmt: skip
    leg_h = (height - thickness) / 2
    for sx in (-1, 1):
        for sy in (-1, 1):
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.02, leg_h],
                pos=[sx * (size_x / 2 - 0.03), sy * (size_y / 2 - 0.03), leg_h - height], rgba=[0.3, 0.2, 0.1, 1.0],
            )  # fmt: skip
    return body


def drive_distance(view: WorldView, clearance: float) -> float:
    """How far to drive straight ahead to stop ``clearance`` m short of the table's near edge:
    the table's centre in the base frame, minus half its depth, minus the clearance."""
    table_in_base = invert_pose(view.base_pose()) @ view.object_pose("table")
    return float(table_in_base[0, 3] - TABLE_SIZE[0] / 2 - clearance)


def drive_waypoint(distance: float, gripper: tuple[float, float]) -> Waypoint:
    """A straight drive of ``distance`` m whose minimum-jerk profile peaks at DRIVE_SPEED
    (peak rate of s is 1.875/T)."""
    duration = max(2.0, 1.875 * abs(distance) / DRIVE_SPEED)
    return Waypoint(round(duration / ACTION_DT) * ACTION_DT, None, None, gripper, base_forward=distance)


class Task(ABC):
    """A seeded, randomized task with a success check and a scripted plan."""

    name: ClassVar[str]
    #: True when the base stays put (the scripted demo and the controller drive only the upper body).
    fixed_base: ClassVar[bool]
    #: Length (s) of a scripted demonstration / default rollout time limit.
    time_limit: ClassVar[float]
    #: Gripper commands (left, right) the episode starts with (1 = closed on an object).
    initial_gripper: ClassVar[tuple[float, float]] = (0.0, 0.0)
    #: Bodies whose poses are the task's observed object state (see the module docstring).
    objects: ClassVar[tuple[str, ...]]

    @abstractmethod
    def build(self, spec: mujoco.MjSpec) -> None:
        """Add the task's objects (tables, free bodies) to the robot's spec."""

    def bind(self, model: mujoco.MjModel) -> None:
        """Cache ids after compilation (the default keeps the model)."""
        self.model = model

    @abstractmethod
    def randomize(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Place objects (and the robot's base in the world) for this episode; the robot is at home."""

    def after_settle(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:  # noqa: B027  (optional hook)
        """Record reference quantities (rest heights) once the scene has settled."""

    @abstractmethod
    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """Whether the task is achieved in the current state."""

    def object_poses(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """World (odometry) 4x4 pose of each body in ``objects`` (from the last kinematics)."""
        return {name: body_pose(model, data, name) for name in self.objects}

    @abstractmethod
    def phases(self) -> list[Phase]:
        """A fresh scripted plan for one episode: phases (functions of a `WorldView`) whose
        waypoints are resolved in object frames when the phase starts (DexMimicGen-style).
        Phases of one plan may share memory (e.g. where an object was picked up), so take a
        new plan per episode."""
