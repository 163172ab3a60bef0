"""Rainbow Robotics RB-Y1 (rby1a): joint groups, tool-centre frames, limits, model path resolution.

This module is the single source of the robot's constants for the simulator (sim_bridge) and the
whole-body controller (mof_core.control). It imports neither MuJoCo nor Pinocchio at module level;
`build_pinocchio_model` imports Pinocchio when called.

Frames
------
* ``base``: the mobile base body; its origin lies on the floor between the wheels' contact
  lines' projection (x forward, y left, z up), at the height of the floor.
* ``left_ee`` / ``right_ee``: the tool-centre frames, fixed to ``link_{left,right}_arm_6`` at
  ``T_link6_ee = [R_x(π) | (0, 0, -TOOL_CENTRE_DEPTH)]``: the origin lies between the finger pads,
  z points along the approach direction (away from the wrist), x along the finger closing axis.
  They are identical in MuJoCo (a site added by the sim loader) and Pinocchio (an added frame).

Conventions between the two libraries (same joint order in both, read from the same MJCF):
MuJoCo stores the free-joint quaternion as (w, x, y, z), Pinocchio as (x, y, z, w); MuJoCo's
free-joint linear velocity is in the world frame, Pinocchio's in the body (base) frame. Use
`qpos_mujoco_to_pinocchio` / `qvel_mujoco_to_pinocchio`.
"""

from __future__ import annotations

import os
import pathlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from mof_core.rigid import rotation_defect

if TYPE_CHECKING:  # pragma: no cover
    import pinocchio as pin

ROBOT_MODEL_NAME = "rby1a"

#: Name of the MJCF free joint of the base in the upstream file, and the name it gets in Pinocchio
#: (pin-pink expects `root_joint`).
MJCF_FREE_JOINT = "world_j"
ROOT_JOINT = "root_joint"

TORSO_JOINTS: tuple[str, ...] = tuple(f"torso_{i}" for i in range(6))
RIGHT_ARM_JOINTS: tuple[str, ...] = tuple(f"right_arm_{i}" for i in range(7))
LEFT_ARM_JOINTS: tuple[str, ...] = tuple(f"left_arm_{i}" for i in range(7))
HEAD_JOINTS: tuple[str, ...] = ("head_0", "head_1")
WHEEL_JOINTS: tuple[str, ...] = ("right_wheel", "left_wheel")
GRIPPER_JOINTS: tuple[str, ...] = ("gripper_finger_r1", "gripper_finger_r2", "gripper_finger_l1", "gripper_finger_l2")
#: Joints driven by position actuators and commanded by joint velocity (22).
ACTUATED_JOINTS: tuple[str, ...] = TORSO_JOINTS + RIGHT_ARM_JOINTS + LEFT_ARM_JOINTS + HEAD_JOINTS
#: Names of the two gripper commands in /wbc/joint_command (0 open, 1 closed).
GRIPPER_COMMANDS: tuple[str, ...] = ("left_gripper", "right_gripper")
#: The full /wbc/joint_command name list, in order.
COMMAND_JOINTS: tuple[str, ...] = ACTUATED_JOINTS + WHEEL_JOINTS + GRIPPER_COMMANDS

#: Finger travel (m): each finger slides this far from closed (0) to fully open; the sign of the
#: joint coordinate differs per finger (r1, l1 in [-0.05, 0]; r2, l2 in [0, 0.05]).
FINGER_TRAVEL = 0.05

#: Distance (m) from the origin of link_*_arm_6 to the tool centre, along the link's -z axis:
#: EE_BODY sits 0.1261 m below link_*_arm_6, the finger bodies 0.2001 m below it, and the finger
#: pads' centres about 0.029 m below the finger bodies (measured on the collision meshes).
TOOL_CENTRE_DEPTH = 0.23

#: Wheel radius (m) and separation (m, between the two wheel centres), read off the model:
#: the wheel bodies sit at (0.228, ∓0.265, 0.1) in the base frame whose origin is on the floor,
#: so the axle height is the rolling radius. Agrees with the `<mobile params="0.53 0.1">` of the
#: SDK's URDF. `wheel_geometry_from_model` recomputes both from an MJCF file (a test compares).
WHEEL_RADIUS = 0.1
WHEEL_SEPARATION = 0.53
#: Axle centre (x, y) in the base frame (m), and the sign σ = (a × ẑ)·x̂ of each wheel joint's axis
#: a (right, left): both axes are -y, so a positive wheel rate drives backwards. The kinematics
#: of the drive live in `mof_core.control.base_drive.DifferentialDrive` (`.rby1()` is built from
#: these; `.from_model()` reads them off a model, and a test checks the two agree).
WHEEL_AXLE_CENTRE = (0.228, 0.0)
WHEEL_AXIS_SIGNS = (-1.0, -1.0)


@dataclass(frozen=True)
class EEFrameSpec:
    """A tool-centre frame: a fixed offset (4x4 SE(3)) from the origin of a parent body."""

    name: str
    parent_body: str
    offset: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        offset = np.asarray(self.offset, dtype=float)
        if offset.shape != (4, 4):
            raise ValueError(f"EEFrameSpec {self.name}: offset must be 4x4, got {offset.shape}")
        orth, det = rotation_defect(offset[:3, :3])
        if not (orth <= 1e-9 and abs(det - 1.0) <= 1e-9):
            raise ValueError(f"EEFrameSpec {self.name}: offset rotation is not in SO(3)")
        if not np.allclose(offset[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError(f"EEFrameSpec {self.name}: offset last row must be [0, 0, 0, 1]")
        offset.setflags(write=False)
        object.__setattr__(self, "offset", offset)


def _tool_offset() -> np.ndarray:
    """T_link6_ee = [R_x(π) | (0, 0, -TOOL_CENTRE_DEPTH)]."""
    offset = np.eye(4)
    offset[:3, :3] = np.diag([1.0, -1.0, -1.0])
    offset[2, 3] = -TOOL_CENTRE_DEPTH
    return offset


EE_FRAMES: dict[str, EEFrameSpec] = {
    "left": EEFrameSpec("left_ee", "link_left_arm_6", _tool_offset()),
    "right": EEFrameSpec("right_ee", "link_right_arm_6", _tool_offset()),
}

_PI = float(np.pi)
#: Joint velocity limits (rad/s). Source: RainbowRobotics/rby1-sdk, models/rby1a/urdf/
#: model_v1.2.urdf, `<limit velocity=...>` of each joint (torso_0..2: 120 deg/s, torso_3..5: 180
#: deg/s, arm joints 0..3: 180 deg/s, 4..5: 360 deg/s, 6: 120 deg/s, head: 3.14 rad/s). Wheels:
#: the MJCF wheel velocity actuators' ctrlrange (±3.14 rad/s, i.e. 0.314 m/s), which is what the
#: simulated robot can follow (the URDF allows 15.7 rad/s).
JOINT_VELOCITY_LIMITS: dict[str, float] = {
    "torso_0": 2 * _PI / 3,
    "torso_1": 2 * _PI / 3,
    "torso_2": 2 * _PI / 3,
    "torso_3": _PI,
    "torso_4": _PI,
    "torso_5": _PI,
    **{f"{side}_arm_{i}": v for side in ("right", "left") for i, v in enumerate((_PI, _PI, _PI, _PI, 2 * _PI, 2 * _PI, 2 * _PI / 3))},
    "head_0": 3.14,
    "head_1": 3.14,
    "right_wheel": 3.14,
    "left_wheel": 3.14,
}

#: Default pose of the actuated joints (rad) that tasks start from: torso leaning forward with
#: the chest upright (shoulders 0.17 m ahead of the base origin, 1.22 m high), tool centres at
#: (0.5, ±0.22, 0.92) m in the base frame pointing down (R = diag(1, -1, -1)), head pitched down.
#: Found with the damped-least-squares IK sim_bridge had then (removed: the controller's IK is the
#: only one now); tests/core/test_robot_model.py::test_home_pose_is_where_its_doc_says checks it.
HOME_POSITIONS: dict[str, float] = {
    "torso_0": 0.0, "torso_1": 0.9, "torso_2": -1.2, "torso_3": 0.3, "torso_4": 0.0, "torso_5": 0.0,
    "right_arm_0": -0.561, "right_arm_1": -0.834, "right_arm_2": 0.492, "right_arm_3": -2.014,
    "right_arm_4": -1.084, "right_arm_5": 1.922, "right_arm_6": -0.908,
    "left_arm_0": -0.561, "left_arm_1": 0.834, "left_arm_2": -0.492, "left_arm_3": -2.014,
    "left_arm_4": 1.084, "left_arm_5": 1.922, "left_arm_6": 0.908,
    "head_0": 0.0, "head_1": 0.8,
}  # fmt: skip

_MENAGERIE_SUBDIR = "rainbow_robotics_rby1"
_MENAGERIE_FILES = ("rby1.xml", "scene.xml")
#: The model shipped inside the package (mof_core/assets/rby1a/, upstream and licence in its
#: README.md): a clone or an install of mof needs nothing beside it.
DEFAULT_MODEL_PATH = pathlib.Path(__file__).resolve().parent / "assets" / "rby1a" / "mujoco" / "flat_act_v1.2.xml"


def _from_menagerie_root(root: pathlib.Path) -> pathlib.Path | None:
    for base in (root / _MENAGERIE_SUBDIR, root):
        for name in _MENAGERIE_FILES:
            if (base / name).is_file():
                return base / name
    return None


def _resolve_explicit(path: pathlib.Path, what: str) -> pathlib.Path:
    if path.is_file():
        return path
    if path.is_dir():
        found = _from_menagerie_root(path)
        if found is not None:
            return found
        raise FileNotFoundError(
            f"{what} {path} is a directory but holds no {_MENAGERIE_SUBDIR}/{_MENAGERIE_FILES[0]} (a MuJoCo Menagerie root)"
        )
    raise FileNotFoundError(f"{what} {path} does not exist")


def resolve_model_path(path: str | os.PathLike[str] | None = None) -> pathlib.Path:
    """Find the RB-Y1 MJCF file; never downloads.

    Order: ``path`` (an MJCF file or a MuJoCo Menagerie root), else ``$MOF_RBY1_MODEL`` (same),
    else ``$MENAGERIE_ROOT/rainbow_robotics_rby1/rby1.xml``, else the model shipped in this
    package, ``mof_core/assets/rby1a/mujoco/flat_act_v1.2.xml`` (`DEFAULT_MODEL_PATH`). Raises
    FileNotFoundError naming every option when none holds a model.
    """
    if path is not None and str(path) != "":
        return _resolve_explicit(pathlib.Path(path).expanduser(), "model path")
    env_path = os.environ.get("MOF_RBY1_MODEL", "")
    if env_path:
        return _resolve_explicit(pathlib.Path(env_path).expanduser(), "$MOF_RBY1_MODEL")
    menagerie = os.environ.get("MENAGERIE_ROOT", "")
    if menagerie:
        found = _from_menagerie_root(pathlib.Path(menagerie).expanduser())
        if found is not None:
            return found
    if DEFAULT_MODEL_PATH.is_file():
        return DEFAULT_MODEL_PATH
    raise FileNotFoundError(
        "no RB-Y1 model found; give one of: an explicit path (MJCF file or MuJoCo Menagerie root), "
        f"$MOF_RBY1_MODEL (currently {env_path!r}), $MENAGERIE_ROOT with {_MENAGERIE_SUBDIR}/ "
        f"(currently {menagerie!r}), or the default {DEFAULT_MODEL_PATH} (missing). Nothing is downloaded."
    )


def wheel_geometry_from_model(path: str | os.PathLike[str] | None = None) -> tuple[float, float]:
    """(radius, separation) of the differential drive read off an MJCF file with MuJoCo.

    radius = axle height of the wheel bodies above the base origin (on the floor);
    separation = distance between the two wheel bodies' origins.
    """
    import mujoco

    model = mujoco.MjModel.from_xml_path(str(resolve_model_path(path)))
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    base = data.xpos[model.body("base").id]
    right = data.xpos[model.body("wheel_r").id] - base
    left = data.xpos[model.body("wheel_l").id] - base
    return float(0.5 * (right[2] + left[2])), float(np.linalg.norm(left - right))


def qpos_mujoco_to_pinocchio(qpos: np.ndarray) -> np.ndarray:
    """MuJoCo qpos → Pinocchio q for this model: free-joint quaternion (w,x,y,z) → (x,y,z,w)."""
    qpos = np.asarray(qpos, dtype=float)
    q = qpos.copy()
    q[3:7] = qpos[[4, 5, 6, 3]]
    return q


def qvel_mujoco_to_pinocchio(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """MuJoCo qvel → Pinocchio v: free-joint linear velocity world → base frame (v_b = Rᵀ v_w).

    The angular part is in the base frame in both libraries.
    """
    qvel = np.asarray(qvel, dtype=float)
    from mof_core.rotation import quaternion_to_matrix  # imported here: it brings torch

    rot = quaternion_to_matrix(np.asarray(qpos, dtype=float)[3:7])  # MuJoCo's (w, x, y, z)
    v = qvel.copy()
    v[:3] = rot.T @ qvel[:3]
    return v


def build_pinocchio_model(path: str | os.PathLike[str] | None = None) -> pin.Model:
    """Pinocchio model of the RB-Y1 from its MJCF, ready for whole-body IK.

    The MJCF free joint is renamed ``root_joint`` (pin-pink's convention) and the two tool-centre
    frames ``left_ee`` / ``right_ee`` of EE_FRAMES are added as OP_FRAMEs:
    oMf(ee) = oMf(parent_body) · offset.
    """
    import warnings

    import pinocchio as pin

    mjcf = resolve_model_path(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        model = pin.buildModelFromMJCF(str(mjcf))
    if model.names[1] == MJCF_FREE_JOINT:
        model.names[1] = ROOT_JOINT
    if model.names[1] != ROOT_JOINT or model.joints[1].shortname() != "JointModelFreeFlyer":
        raise ValueError(f"{mjcf}: expected the first joint to be the free joint {MJCF_FREE_JOINT}, got {model.names[1]}")
    for i in range(len(model.frames)):
        if model.frames[i].name == MJCF_FREE_JOINT:
            frame = model.frames[i]
            frame.name = ROOT_JOINT
            model.frames[i] = frame
    for spec in EE_FRAMES.values():
        if not model.existFrame(spec.parent_body):
            raise ValueError(f"{mjcf}: body {spec.parent_body} (parent of {spec.name}) not in the model")
        parent_id = model.getFrameId(spec.parent_body)
        parent = model.frames[parent_id]
        placement = parent.placement * pin.SE3(spec.offset)
        model.addFrame(pin.Frame(spec.name, parent.parentJoint, parent_id, placement, pin.FrameType.OP_FRAME))
    return model


def joint_index(names: tuple[str, ...] | list[str], wanted: tuple[str, ...]) -> np.ndarray:
    """Indices of ``wanted`` in ``names``; KeyError naming the missing ones."""
    lookup = {n: i for i, n in enumerate(names)}
    missing = [n for n in wanted if n not in lookup]
    if missing:
        raise KeyError(f"joints not found: {missing}")
    return np.array([lookup[n] for n in wanted], dtype=int)


def describe() -> dict[str, Any]:
    """A JSON-friendly summary of the constants (saved with datasets and checkpoints)."""
    return {
        "robot_model": ROBOT_MODEL_NAME,
        "actuated_joints": list(ACTUATED_JOINTS),
        "wheel_joints": list(WHEEL_JOINTS),
        "wheel_radius": WHEEL_RADIUS,
        "wheel_separation": WHEEL_SEPARATION,
        "ee_frames": {k: {"parent_body": v.parent_body, "offset": v.offset.tolist()} for k, v in EE_FRAMES.items()},
    }
