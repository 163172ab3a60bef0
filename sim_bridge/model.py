"""Load the RB-Y1 MJCF and add what the upstream file lacks, through `mujoco.MjSpec`.

Added to the model (names are part of the sim contract, docs/sim.md):

* sites ``left_ee`` / ``right_ee`` on ``link_*_arm_6`` at `mof_core.robot_model.EE_FRAMES`
  (the tool centres; Pinocchio gets the same frames from `build_pinocchio_model`);
* cameras ``head`` (on ``link_head_2``, looking along the head's x axis) and ``left_wrist`` /
  ``right_wrist`` (on ``link_*_arm_6``, looking past the fingers along the approach axis);
  rendered at ``image_size`` (H, W), 84×84 by default;
* force/torque sensors ``{left,right}_wrist_force`` / ``_torque`` at sites ``*_wrist_ft`` on
  ``link_*_arm_6`` (raw readings: they include the hand's weight; the gravity-free external
  wrench the bridge publishes is computed from contacts, see `sim_bridge.sensors`);
* joint velocity limits: numeric fields ``vel_limit/<joint>`` (rad/s) holding
  `JOINT_VELOCITY_LIMITS`, which `sim_bridge.actuation` enforces on every command.

Changed, because the upstream file cannot drive the base otherwise: the floor gets friction
(condim 3, μ = ``floor_friction``; upstream it is frictionless, condim 1), the wheel velocity
actuators get gain ``wheel_kv`` (upstream kv = 1 against a joint damping of 50, so the wheels
cannot turn) and the wheel joints lose their damping. Shadows and reflections are switched off
so software rendering stays cheap.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from mof_core import robot_model as rm
from mof_core.rotation import matrix_to_quaternion

CAMERA_NAMES: tuple[str, ...] = ("head", "left_wrist", "right_wrist")
#: Bodies the loader attaches sites, cameras and fixes to (the RB-Y1 SDK's names).
REQUIRED_BODIES: tuple[str, ...] = (
    "base", "wheel_r", "wheel_l", "link_head_2", "link_left_arm_6", "link_right_arm_6",
    "EE_BODY_L", "EE_BODY_R", "ee_finger_l1", "ee_finger_l2", "ee_finger_r1", "ee_finger_r2",
)  # fmt: skip
#: Extra radius (m) of the wheels' collision cylinders over WHEEL_RADIUS. At 0 the wheels and
#: the (frictionless) casters share the weight (about 920 N and 380 N), so the base stands
#: steady on them; 1 mm more lifted the casters off and let the base rock on its axle.
TYRE = 0.0


def camera_quat(forward: ArrayLike, up: ArrayLike) -> np.ndarray:
    """Orientation of a MuJoCo camera (looks along its -z, image up is its +y) in its body."""
    f = np.asarray(forward, dtype=float)
    f = f / np.linalg.norm(f)
    u = np.asarray(up, dtype=float)
    u = u - f * (u @ f)
    u = u / np.linalg.norm(u)
    x = np.cross(u, -f)
    return matrix_to_quaternion(np.column_stack([x, u, -f]))  # (w, x, y, z), MuJoCo's order


@dataclass(frozen=True)
class SimModelConfig:
    """What the loader builds. ``cameras=()`` gives the low-dimensional model (no cameras)."""

    model_path: str | None = None
    cameras: tuple[str, ...] = CAMERA_NAMES
    image_size: tuple[int, int] = (84, 84)
    camera_fovy_deg: float = 70.0
    floor_friction: float = 1.0
    wheel_kv: float = 400.0
    timestep: float = 0.002

    def __post_init__(self) -> None:
        unknown = [c for c in self.cameras if c not in CAMERA_NAMES]
        if unknown:
            raise ValueError(f"SimModelConfig.cameras: unknown camera(s) {unknown}; known: {list(CAMERA_NAMES)}")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"SimModelConfig.cameras has duplicates: {list(self.cameras)}")
        h, w = self.image_size
        if not (8 <= int(h) <= 1024 and 8 <= int(w) <= 1024):
            raise ValueError(f"SimModelConfig.image_size must be within 8..1024 pixels, got {self.image_size}")
        if not 10.0 <= self.camera_fovy_deg <= 150.0:
            raise ValueError(f"SimModelConfig.camera_fovy_deg out of 10..150: {self.camera_fovy_deg}")
        if not 0.1 <= self.floor_friction <= 3.0:
            raise ValueError(f"SimModelConfig.floor_friction out of 0.1..3: {self.floor_friction}")
        if not self.wheel_kv > 0:
            raise ValueError(f"SimModelConfig.wheel_kv must be > 0, got {self.wheel_kv}")
        if not 1e-4 <= self.timestep <= 0.01:
            raise ValueError(f"SimModelConfig.timestep out of 1e-4..1e-2 s: {self.timestep}")

    @property
    def low_dim(self) -> bool:
        return not self.cameras


def _add_cameras(spec: mujoco.MjSpec, config: SimModelConfig) -> None:
    if "head" in config.cameras:
        spec.body("link_head_2").add_camera(
            name="head", pos=[0.09, 0.0, 0.06], quat=camera_quat([1, 0, 0], [0, 0, 1]), fovy=config.camera_fovy_deg
        )
    for side in ("left", "right"):
        name = f"{side}_wrist"
        if name not in config.cameras:
            continue
        # Beside the hand housing (on the y side of link 6, off the fingers' closing axis x),
        # looking down the approach axis at a point past the finger tips, so both fingers and
        # the grasped object show.
        sign = 1.0 if side == "left" else -1.0
        pos = np.array([0.0, sign * 0.085, -0.13])
        target = np.array([0.0, 0.0, -rm.TOOL_CENTRE_DEPTH - 0.12])
        spec.body(f"link_{side}_arm_6").add_camera(
            name=name, pos=pos.tolist(), quat=camera_quat(target - pos, [1, 0, 0]), fovy=config.camera_fovy_deg
        )


def _add_ee_sites_and_sensors(spec: mujoco.MjSpec) -> None:
    for side, ee in rm.EE_FRAMES.items():
        body = spec.body(ee.parent_body)
        if body is None:
            raise ValueError(f"model has no body {ee.parent_body} (parent of {ee.name})")
        body.add_site(
            name=ee.name,
            pos=ee.offset[:3, 3].tolist(),
            quat=matrix_to_quaternion(np.asarray(ee.offset[:3, :3], dtype=float)),
            size=[0.008, 0.008, 0.008],
            rgba=[1, 0.2, 0.2, 0.0],
            group=5,
        )
        body.add_site(name=f"{side}_wrist_ft", pos=[0, 0, 0], size=[0.01, 0.01, 0.01], rgba=[0, 0, 0, 0], group=5)
        spec.add_sensor(
            name=f"{side}_wrist_force", type=mujoco.mjtSensor.mjSENS_FORCE, objtype=mujoco.mjtObj.mjOBJ_SITE,
            objname=f"{side}_wrist_ft",
        )  # fmt: skip
        spec.add_sensor(
            name=f"{side}_wrist_torque", type=mujoco.mjtSensor.mjSENS_TORQUE, objtype=mujoco.mjtObj.mjOBJ_SITE,
            objname=f"{side}_wrist_ft",
        )  # fmt: skip


def _fix_base_drive(spec: mujoco.MjSpec, config: SimModelConfig) -> None:
    floor = spec.geom("floor")
    if floor is None:
        floor = spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.25])
    floor.condim = 3
    floor.friction = [config.floor_friction, 0.005, 0.0001]
    # The base's own collision meshes (its casters) rest on the floor too; with floor friction
    # they would brake the robot. They slide frictionlessly (priority 1, condim 1), so only the
    # wheels have traction.
    base = spec.body("base")
    for geom in base.geoms:
        if geom.contype or geom.conaffinity:
            geom.priority = 1
            geom.condim = 1
            geom.friction = [0.0, 0.0, 0.0]
    # The wheels' collision meshes are coarse polygons that sink below the casters; a cylinder
    # of the wheel radius (plus TYRE) gives them a round rolling surface of the nominal radius.
    for wheel in ("wheel_r", "wheel_l"):
        body = spec.body(wheel)
        for geom in body.geoms:
            geom.contype = 0
            geom.conaffinity = 0
        body.add_geom(
            name=f"{wheel}_tyre", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[rm.WHEEL_RADIUS + TYRE, 0.02, 0],
            quat=[np.sqrt(0.5), np.sqrt(0.5), 0, 0], friction=[1.0, 0.005, 0.0001], group=3, condim=3,
        )  # fmt: skip
    for joint in rm.WHEEL_JOINTS:
        spec.joint(joint).damping = [0.0, 0.0, 0.0]
        spec.joint(joint).armature = 0.05
    for actuator in spec.actuators:
        if actuator.target in rm.WHEEL_JOINTS:
            actuator.gainprm[0] = config.wheel_kv
            actuator.biasprm[2] = -config.wheel_kv
            lim = rm.JOINT_VELOCITY_LIMITS[actuator.target]
            actuator.ctrlrange = [-lim, lim]
            actuator.forcelimited = True
            actuator.forcerange = [-150.0, 150.0]
    # Upstream gives the 33 g fingers the arm joints' armature (10 kg on a slide joint), which
    # makes a gripper take seconds to close; a light armature keeps the finger PD stiff and fast.
    for joint in rm.GRIPPER_JOINTS:
        spec.joint(joint).armature = 0.2
        spec.joint(joint).damping = [2.0, 0.0, 0.0]
    # In the upstream file the left hand's fingers are not mirrored like the right hand's
    # (ee_finger_l2 lacks the 180° turn about z that ee_finger_r2 has), so both left fingers'
    # pads sit on the same side and the left gripper cannot close on anything. Mirror them as
    # on the right hand.
    l1, l2 = spec.body("ee_finger_l1"), spec.body("ee_finger_l2")
    if l1 is not None and l2 is not None and np.allclose(l2.quat, [1, 0, 0, 0]):
        r1, r2 = spec.body("ee_finger_r1"), spec.body("ee_finger_r2")
        l1.pos = np.array(r1.pos)
        l2.pos = np.array(r2.pos)
        l2.quat = np.array(r2.quat)
    # Stiffer, grippier finger pads: with MuJoCo's default soft contact (solref 0.02 s) an 80 N
    # pinch sinks ~7 mm into the object; priority makes the pads' parameters govern the contact.
    for finger in ("ee_finger_r1", "ee_finger_r2", "ee_finger_l1", "ee_finger_l2"):
        for geom in spec.body(finger).geoms:
            if geom.contype or geom.conaffinity:
                geom.priority = 2
                geom.solref = [0.005, 1.0]
                geom.friction = [1.5, 0.02, 0.002]
                geom.condim = 4
    # The fingers are siblings of the hand housing (EE_BODY_*), not its children, so MuJoCo's
    # parent-child filter does not stop their collision meshes from rubbing on the housing,
    # which stalls the fingers half-way.
    for side in ("R", "L"):
        for k in ("1", "2"):
            spec.add_exclude(bodyname1=f"EE_BODY_{side}", bodyname2=f"ee_finger_{side.lower()}{k}")


def _add_velocity_limits(spec: mujoco.MjSpec) -> None:
    for joint, limit in rm.JOINT_VELOCITY_LIMITS.items():
        spec.add_numeric(name=f"vel_limit/{joint}", data=[float(limit)])


def _rendering_settings(spec: mujoco.MjSpec, config: SimModelConfig) -> None:
    h, w = config.image_size
    spec.visual.global_.offwidth = max(int(w), 640)
    spec.visual.global_.offheight = max(int(h), 480)
    spec.visual.quality.shadowsize = 0
    for material in spec.materials:
        material.reflectance = 0.0
    for light in spec.lights:
        light.castshadow = False


def load_robot_spec(config: SimModelConfig | None = None) -> mujoco.MjSpec:
    """The RB-Y1 MjSpec with EE sites, cameras, wrist F/T sensors and velocity limits added.

    Tasks add their objects to the returned spec before `compile_spec`.
    """
    config = config or SimModelConfig()
    path = rm.resolve_model_path(config.model_path)
    spec = mujoco.MjSpec.from_file(str(path))
    spec.option.timestep = config.timestep
    # Grasps: elliptic friction cones with a high impedance ratio make static friction stiff,
    # so a pinched object does not creep out of the fingers under its own weight.
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    # The wheels' velocity servos are stiff against the wheels' small inertia; implicitfast
    # integrates actuator damping implicitly, so they neither oscillate nor need a tiny step.
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    spec.option.iterations = 50
    if spec.joint(rm.MJCF_FREE_JOINT) is None:
        raise ValueError(f"{path}: no free joint {rm.MJCF_FREE_JOINT!r}; is this the RB-Y1 model?")
    missing = [j for j in rm.ACTUATED_JOINTS + rm.WHEEL_JOINTS + rm.GRIPPER_JOINTS if spec.joint(j) is None]
    if missing:
        raise ValueError(f"{path}: joints missing from the model: {missing}")
    missing = [b for b in REQUIRED_BODIES if spec.body(b) is None]
    if missing:
        raise ValueError(f"{path}: bodies the loader attaches to are missing: {missing} (RB-Y1 SDK names expected)")
    _fix_base_drive(spec, config)
    _add_ee_sites_and_sensors(spec)
    _add_cameras(spec, config)
    _add_velocity_limits(spec)
    _rendering_settings(spec, config)
    return spec


def compile_spec(spec: mujoco.MjSpec) -> mujoco.MjModel:
    """Compile (with the mesh directory resolved relative to the model file by MjSpec)."""
    return spec.compile()


def load_model(config: SimModelConfig | None = None) -> mujoco.MjModel:
    """The robot alone (no task objects), compiled."""
    return compile_spec(load_robot_spec(config))


def default_gl_backend() -> str:
    """MUJOCO_GL to use on a display-less machine (osmesa unless the user chose one)."""
    return os.environ.get("MUJOCO_GL", "osmesa")
