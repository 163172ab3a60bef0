"""Conversions between ROS 2 messages and numpy, shared by every node.

A node never touches message fields itself: it calls one of these functions, which check what they
read and raise `ValueError` naming the field that is wrong (a chunk whose `actions` length is not
`horizon * action_dim`, an image whose `data` does not fill `height * step`, router weights that do
not sum to 1, a non-finite number). Nothing is changed on bad input: the caller gets the error and
keeps whatever it had.

Conventions:
- Time is carried as integer nanoseconds (`stamp_ns`), the same clock the message used (sim time
  under `use_sim_time`). `builtin_interfaces/Time` ↔ ns is exact.
- Poses are 4x4 homogeneous matrices ``T = [[R, p], [0, 1]]`` (float64). ROS quaternions are
  (x, y, z, w); the conversion uses Shepperd's method so it is stable for every rotation.
- An ActionChunk's ``actions`` is ``horizon × action_dim`` row-major float32 (mof_msgs doc):
  action i is due at ``stamp + i·dt``, expressed in ``header.frame_id`` at ``stamp`` (the one
  frame field, as in every stamped ROS message). Its ROS-free form, and the one validator of
  chunks, is `mof_core.control.chunk.ActionChunkData`: these functions only map fields.
- ObjectPoses carries named poses in ``header.frame_id`` ("base" in this stack: the base frame at
  the stamp); quaternions go through `mof_core.rotation` (the project's one conversion).
- RouterWeights ``weights`` is the late-phase mean of ``per_step`` (steps × experts, row-major)
  over its last `LATE_PHASE_STEPS` rows, exactly as the paper's router analysis defines it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import WrenchStamped
from mof_msgs.msg import ActionChunk, ObjectPoses, RouterWeights
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Image, JointState, PointCloud2, PointField

from mof_core import rotation
from mof_core.analysis.router_plot import LATE_PHASE_STEPS, late_phase_weights
from mof_core.control.chunk import ActionChunkData
from mof_core.rigid import rotation_defect

#: tolerance on "sums to 1" for router weights carried as float32.
WEIGHT_SUM_TOL = 1e-4
_NS = 1_000_000_000


# --------------------------------------------------------------------------------------------- time
def stamp_to_ns(stamp: Time) -> int:
    """``builtin_interfaces/Time`` → integer nanoseconds (exact)."""
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> Time:
    """Integer nanoseconds (≥ 0) → ``builtin_interfaces/Time`` (exact)."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ValueError(f"stamp_ns must be >= 0, got {stamp_ns}")
    sec, nanosec = divmod(stamp_ns, _NS)
    return Time(sec=sec, nanosec=nanosec)


# ----------------------------------------------------------------------------------- quaternions
def quaternion_xyzw_to_matrix(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), ROS's order → 3x3 rotation matrix.

    The quaternion is normalised first; a zero or non-finite quaternion raises `ValueError`. The
    math is `mof_core.rotation.quaternion_to_matrix` (one implementation in the house).
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"quaternion must be 4 finite numbers (x, y, z, w), got {q!r}")
    if float(np.linalg.norm(q)) < 1e-9:
        raise ValueError("quaternion has zero norm")
    return np.asarray(rotation.quaternion_to_matrix(q, scalar_first=False), dtype=np.float64)


def matrix_to_quaternion_xyzw(rotation_matrix: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix → unit quaternion (x, y, z, w) with w ≥ 0
    (`mof_core.rotation.matrix_to_quaternion`, Shepperd's method)."""
    r = np.asarray(rotation_matrix, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ValueError(f"rotation must be a finite 3x3 matrix, got shape {r.shape}")
    return np.asarray(rotation.matrix_to_quaternion(r, scalar_first=False), dtype=np.float64)


# ---------------------------------------------------------------------------------- action chunk
def action_chunk_to_msg(chunk: ActionChunkData) -> ActionChunk:
    """`ActionChunkData` (valid by construction) → ActionChunk: ``actions`` row-major into float32[]."""
    msg = ActionChunk()
    msg.header.stamp = ns_to_stamp(chunk.stamp_ns)
    msg.header.frame_id = chunk.frame_id
    msg.dt = chunk.dt
    msg.horizon = chunk.horizon
    msg.action_dim = chunk.action_dim
    msg.channel_names = list(chunk.channel_names)
    msg.actions = chunk.actions.astype(np.float32).ravel().tolist()
    return msg


def action_chunk_from_msg(msg: ActionChunk) -> ActionChunkData:
    """ActionChunk → `ActionChunkData`; its validation's `ValueError` names the inconsistent field."""
    return ActionChunkData.from_flat(
        stamp_to_ns(msg.header.stamp), float(msg.dt), int(msg.horizon), int(msg.action_dim), tuple(msg.channel_names),
        msg.actions, msg.header.frame_id,
    )


# -------------------------------------------------------------------------------- router weights
@dataclass(frozen=True)
class RouterWeightsData:
    """Router weights of one chunk: ``per_step`` (steps, experts), ``weights`` (experts,)."""

    stamp_ns: int
    expert_names: tuple[str, ...]
    weights: np.ndarray
    per_step: np.ndarray
    mode: str


ROUTER_MODES = ("router", "uniform", "single")


def late_phase_mean(per_step: np.ndarray, late_steps: int = LATE_PHASE_STEPS) -> np.ndarray:
    """`mof_core.analysis.router_plot.late_phase_weights` of one chunk's (steps, experts) weights,
    renormalised to 1 (each row sums to 1, so the mean does too; this only removes rounding)."""
    per_step = np.asarray(per_step, dtype=np.float64)
    if per_step.ndim != 2 or per_step.shape[0] < 1 or per_step.shape[1] < 1:
        raise ValueError(f"per_step must be (steps >= 1, experts >= 1), got shape {per_step.shape}")
    if late_steps < 1:
        raise ValueError(f"late_steps must be >= 1, got {late_steps}")
    mean = late_phase_weights(per_step, int(late_steps))
    return mean / mean.sum()


def _check_router(per_step: np.ndarray, expert_names: Sequence[str], mode: str) -> None:
    if per_step.ndim != 2 or per_step.shape[0] < 1:
        raise ValueError(f"per_step must be (steps >= 1, experts), got shape {per_step.shape}")
    if len(expert_names) != per_step.shape[1] or len(expert_names) < 1:
        raise ValueError(
            f"expert_names has {len(expert_names)} names but per_step has {per_step.shape[1]} experts"
        )
    if not np.all(np.isfinite(per_step)):
        raise ValueError("router weights contain non-finite values")
    if np.any(per_step < -WEIGHT_SUM_TOL):
        raise ValueError("router weights must be non-negative")
    sums = per_step.sum(axis=1)
    if np.any(np.abs(sums - 1.0) > WEIGHT_SUM_TOL):
        raise ValueError(f"every denoising step's router weights must sum to 1, got sums {sums.tolist()}")
    if mode not in ROUTER_MODES:
        raise ValueError(f"router mode must be one of {ROUTER_MODES}, got {mode!r}")


def router_weights_to_msg(
    per_step: np.ndarray, expert_names: Sequence[str], mode: str, stamp_ns: int
) -> RouterWeights:
    """Build a RouterWeights message; ``weights`` is the late-phase mean of ``per_step``."""
    per_step = np.asarray(per_step, dtype=np.float64)
    _check_router(per_step, expert_names, mode)
    msg = RouterWeights()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.expert_names = [str(n) for n in expert_names]
    msg.weights = late_phase_mean(per_step).astype(np.float32).tolist()
    msg.per_step = per_step.astype(np.float32).ravel().tolist()
    msg.steps = int(per_step.shape[0])
    msg.mode = mode
    return msg


def router_weights_from_msg(msg: RouterWeights) -> RouterWeightsData:
    """Read RouterWeights back; checks per_step's size, that rows and ``weights`` sum to 1."""
    names = tuple(msg.expert_names)
    steps = int(msg.steps)
    flat = np.asarray(msg.per_step, dtype=np.float64)
    if len(names) < 1 or flat.size != steps * len(names):
        raise ValueError(
            f"RouterWeights.per_step has {flat.size} values, expected steps*experts = {steps}*{len(names)}"
        )
    per_step = flat.reshape(steps, len(names))
    _check_router(per_step, names, msg.mode)
    weights = np.asarray(msg.weights, dtype=np.float64)
    if weights.shape != (len(names),):
        raise ValueError(f"RouterWeights.weights has {weights.size} values for {len(names)} experts")
    if abs(float(weights.sum()) - 1.0) > WEIGHT_SUM_TOL:
        raise ValueError(f"RouterWeights.weights must sum to 1, got {float(weights.sum())}")
    return RouterWeightsData(
        stamp_ns=stamp_to_ns(msg.header.stamp), expert_names=names, weights=weights, per_step=per_step,
        mode=msg.mode,
    )


# ---------------------------------------------------------------------------------- joint states
@dataclass(frozen=True)
class JointStateData:
    """A JointState as numpy, with lookup by name. ``velocity`` is empty when not sent."""

    stamp_ns: int
    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray

    def positions(self, names: Sequence[str]) -> np.ndarray:
        """Positions of ``names`` in that order; `KeyError` lists every missing joint."""
        return self._select(self.position, names, "position")

    def velocities(self, names: Sequence[str]) -> np.ndarray:
        """Velocities of ``names`` in that order; `KeyError` lists every missing joint."""
        if self.velocity.size == 0:
            raise KeyError("JointState carries no velocities")
        return self._select(self.velocity, names, "velocity")

    def _select(self, values: np.ndarray, names: Sequence[str], what: str) -> np.ndarray:
        index = {n: i for i, n in enumerate(self.names)}
        missing = [n for n in names if n not in index]
        if missing:
            raise KeyError(f"JointState {what} lacks joints {missing}")
        return values[[index[n] for n in names]]


def joint_state_to_msg(
    names: Sequence[str],
    position: np.ndarray | Sequence[float],
    velocity: np.ndarray | Sequence[float] | None,
    stamp_ns: int,
) -> JointState:
    """Build a JointState (no effort); ``velocity=None`` leaves the velocity field empty."""
    position = np.asarray(position, dtype=np.float64).ravel()
    if len(names) != position.size:
        raise ValueError(f"{len(names)} joint names but {position.size} positions")
    msg = JointState()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.name = [str(n) for n in names]
    msg.position = position.tolist()
    if velocity is not None:
        velocity = np.asarray(velocity, dtype=np.float64).ravel()
        if velocity.size != position.size:
            raise ValueError(f"{position.size} positions but {velocity.size} velocities")
        msg.velocity = velocity.tolist()
    return msg


def joint_state_from_msg(msg: JointState) -> JointStateData:
    """Read a JointState; checks name/position/velocity lengths, names unique, values finite."""
    names = tuple(msg.name)
    position = np.asarray(msg.position, dtype=np.float64)
    velocity = np.asarray(msg.velocity, dtype=np.float64)
    if position.size != len(names):
        raise ValueError(f"JointState has {len(names)} names but {position.size} positions")
    if velocity.size not in (0, len(names)):
        raise ValueError(f"JointState has {len(names)} names but {velocity.size} velocities")
    if len(set(names)) != len(names):
        raise ValueError("JointState names contain duplicates")
    if not (np.all(np.isfinite(position)) and np.all(np.isfinite(velocity))):
        raise ValueError("JointState contains non-finite positions or velocities")
    return JointStateData(stamp_to_ns(msg.header.stamp), names, position, velocity)


# ------------------------------------------------------------------------------------- odometry
@dataclass(frozen=True)
class OdometryData:
    """Base pose ``pose`` (4x4, child frame in frame_id) and twist (v, ω) in the child frame."""

    stamp_ns: int
    pose: np.ndarray
    linear_velocity: np.ndarray
    angular_velocity: np.ndarray
    frame_id: str
    child_frame_id: str


def pose_matrix(position: Sequence[float] | np.ndarray, quaternion_xyzw: Sequence[float] | np.ndarray) -> np.ndarray:
    """Position + quaternion (x, y, z, w) → 4x4 homogeneous pose."""
    p = np.asarray(position, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"position must be 3 finite numbers, got {p!r}")
    pose = np.eye(4)
    pose[:3, :3] = quaternion_xyzw_to_matrix(quaternion_xyzw)
    pose[:3, 3] = p
    return pose


def _check_pose(pose: np.ndarray, what: str) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {pose.shape}")
    orth, det = rotation_defect(pose[:3, :3])
    if orth > 1e-6 or det < 0:
        raise ValueError(f"{what} rotation block is not a rotation matrix")
    return pose


def odometry_to_msg(
    pose: np.ndarray,
    linear_velocity: Sequence[float] | np.ndarray,
    angular_velocity: Sequence[float] | np.ndarray,
    stamp_ns: int,
    frame_id: str = "odom",
    child_frame_id: str = "base",
) -> Odometry:
    """Build an Odometry from a 4x4 base pose in ``frame_id`` and a twist in ``child_frame_id``."""
    pose = _check_pose(pose, "odometry pose")
    msg = Odometry()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    q = matrix_to_quaternion_xyzw(pose[:3, :3])
    p = msg.pose.pose.position
    p.x, p.y, p.z = (float(v) for v in pose[:3, 3])
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    lv, av = np.asarray(linear_velocity, dtype=np.float64), np.asarray(angular_velocity, dtype=np.float64)
    if lv.shape != (3,) or av.shape != (3,):
        raise ValueError("linear_velocity and angular_velocity must have 3 components each")
    t = msg.twist.twist
    t.linear.x, t.linear.y, t.linear.z = (float(v) for v in lv)
    t.angular.x, t.angular.y, t.angular.z = (float(v) for v in av)
    return msg


def odometry_from_msg(msg: Odometry) -> OdometryData:
    """Read an Odometry: the base pose as 4x4 (quaternion normalised) and the twist."""
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    pose = pose_matrix([p.x, p.y, p.z], [o.x, o.y, o.z, o.w])
    t = msg.twist.twist
    lin = np.array([t.linear.x, t.linear.y, t.linear.z], dtype=np.float64)
    ang = np.array([t.angular.x, t.angular.y, t.angular.z], dtype=np.float64)
    if not (np.all(np.isfinite(lin)) and np.all(np.isfinite(ang))):
        raise ValueError("Odometry twist contains non-finite values")
    return OdometryData(stamp_to_ns(msg.header.stamp), pose, lin, ang, msg.header.frame_id, msg.child_frame_id)


# --------------------------------------------------------------------------------------- images
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}


def image_to_msg(rgb: np.ndarray, stamp_ns: int, frame_id: str = "") -> Image:
    """(H, W, 3) uint8 RGB → sensor_msgs/Image ``rgb8`` (step = 3W, big-endian flag 0)."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    msg = Image()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(rgb.shape[0]), int(rgb.shape[1])
    msg.encoding = "rgb8"
    msg.is_bigendian = 0
    msg.step = 3 * msg.width
    msg.data = np.ascontiguousarray(rgb).tobytes()
    return msg


def image_from_msg(msg: Image) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) → (H, W, 3) uint8 RGB.

    Honours ``step`` (row padding). Other encodings raise `ValueError` naming the encoding.
    """
    channels = _CHANNELS.get(msg.encoding)
    if channels is None:
        raise ValueError(f"unsupported image encoding {msg.encoding!r}; expected one of {sorted(_CHANNELS)}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h < 1 or w < 1 or step < w * channels:
        raise ValueError(f"image size {h}x{w} with step {step} is inconsistent with {msg.encoding}")
    buf = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if buf.size != h * step:
        raise ValueError(f"image data has {buf.size} bytes, expected height*step = {h}*{step}")
    pixels = buf.reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    if msg.encoding == "mono8":
        return np.repeat(pixels, 3, axis=2)
    if msg.encoding.startswith("bgr"):
        pixels = pixels[:, :, 2::-1]
    return np.ascontiguousarray(pixels[:, :, :3])


# -------------------------------------------------------------------------------------- wrenches
def wrench_to_msg(force: Sequence[float] | np.ndarray, torque: Sequence[float] | np.ndarray, stamp_ns: int,
                  frame_id: str) -> WrenchStamped:
    """Force (N) and torque (N·m), both 3-vectors in ``frame_id`` → WrenchStamped."""
    f, t = np.asarray(force, dtype=np.float64), np.asarray(torque, dtype=np.float64)
    if f.shape != (3,) or t.shape != (3,):
        raise ValueError("force and torque must have 3 components each")
    msg = WrenchStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = (float(v) for v in f)
    msg.wrench.torque.x, msg.wrench.torque.y, msg.wrench.torque.z = (float(v) for v in t)
    return msg


def wrench_from_msg(msg: WrenchStamped) -> tuple[int, np.ndarray]:
    """WrenchStamped → (stamp_ns, [fx, fy, fz, tx, ty, tz]); non-finite values raise."""
    f, t = msg.wrench.force, msg.wrench.torque
    w = np.array([f.x, f.y, f.z, t.x, t.y, t.z], dtype=np.float64)
    if not np.all(np.isfinite(w)):
        raise ValueError("wrench contains non-finite values")
    return stamp_to_ns(msg.header.stamp), w


# ---------------------------------------------------------------------------------- point clouds
_POINT_FIELD_FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32


def pointcloud_to_msg(xyz: np.ndarray, stamp_ns: int, frame_id: str) -> PointCloud2:
    """(N, 3) float points → an unorganized PointCloud2 with float32 fields x, y, z."""
    xyz = np.ascontiguousarray(np.asarray(xyz, dtype=np.float32))
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {xyz.shape}")
    msg = PointCloud2()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = 1, int(xyz.shape[0])
    msg.fields = [PointField(name=n, offset=4 * i, datatype=_POINT_FIELD_FLOAT32, count=1) for i, n in enumerate("xyz")]
    msg.is_bigendian = False
    msg.point_step = 12
    msg.row_step = 12 * msg.width
    msg.is_dense = bool(np.all(np.isfinite(xyz)))
    msg.data = xyz.tobytes()
    return msg


def pointcloud_from_msg(msg: PointCloud2) -> tuple[int, str, np.ndarray]:
    """PointCloud2 with float32 x, y, z fields → (stamp_ns, frame_id, (N, 3) float32 finite points).

    Other fields (rgb, intensity) are skipped using ``point_step``; non-finite points (no depth)
    are dropped. A cloud without float32 x/y/z, or with inconsistent sizes, raises `ValueError`.
    """
    offsets = {}
    for f in msg.fields:
        if f.name in ("x", "y", "z"):
            if f.datatype != _POINT_FIELD_FLOAT32 or f.count != 1:
                raise ValueError(f"point field {f.name!r} must be one float32, got datatype {f.datatype} x{f.count}")
            offsets[f.name] = int(f.offset)
    if set(offsets) != {"x", "y", "z"}:
        raise ValueError(f"point cloud lacks float32 fields x, y, z (has {[f.name for f in msg.fields]})")
    if msg.is_bigendian:
        raise ValueError("big-endian point clouds are not supported")
    n = int(msg.height) * int(msg.width)
    step = int(msg.point_step)
    buf = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if step < 12 or buf.size < n * step or int(msg.row_step) * int(msg.height) != buf.size:
        raise ValueError(f"point cloud data has {buf.size} bytes for {n} points of {step} bytes (row_step {msg.row_step})")
    rows = buf.reshape(int(msg.height), int(msg.row_step))[:, : int(msg.width) * step].reshape(n, step)
    xyz = np.stack([rows[:, offsets[a] : offsets[a] + 4].copy().view("<f4")[:, 0] for a in "xyz"], axis=1)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    return stamp_to_ns(msg.header.stamp), msg.header.frame_id, xyz


# ---------------------------------------------------------------------------------- object poses
@dataclass(frozen=True)
class ObjectPosesData:
    """Named object poses: ``poses`` (K, 4, 4) float64, ``poses[i]`` the pose of ``names[i]`` in
    ``frame_id`` at ``stamp_ns``."""

    stamp_ns: int
    frame_id: str
    names: tuple[str, ...]
    poses: np.ndarray


def _check_object_names(names: Sequence[str], n_poses: int) -> tuple[str, ...]:
    names = tuple(str(n) for n in names)
    if len(names) != n_poses:
        raise ValueError(f"ObjectPoses has {len(names)} names but {n_poses} poses")
    if len(set(names)) != len(names) or any(not n for n in names):
        raise ValueError(f"ObjectPoses names must be distinct and non-empty, got {list(names)}")
    return names


def object_poses_to_msg(names: Sequence[str], poses: np.ndarray, stamp_ns: int, frame_id: str = "base") -> ObjectPoses:
    """Names and (K, 4, 4) rigid poses in ``frame_id`` → mof_msgs/ObjectPoses."""
    from geometry_msgs.msg import Pose

    from mof_core.rotation import matrix_to_quaternion

    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"object poses must be (K, 4, 4), got shape {poses.shape}")
    names = _check_object_names(names, poses.shape[0])
    for name, pose in zip(names, poses):
        _check_pose(pose, f"pose of object {name!r}")
    if not frame_id:
        raise ValueError("ObjectPoses frame_id must name the frame of the poses")
    msg = ObjectPoses()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.names = list(names)
    quats = matrix_to_quaternion(poses[:, :3, :3], scalar_first=False) if len(names) else np.zeros((0, 4))
    out = []
    for pose, q in zip(poses, quats):
        m = Pose()
        m.position.x, m.position.y, m.position.z = (float(v) for v in pose[:3, 3])
        m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w = (float(v) for v in q)
        out.append(m)
    msg.poses = out
    return msg


def object_poses_from_msg(msg: ObjectPoses) -> ObjectPosesData:
    """Read an ObjectPoses: (K, 4, 4) poses (quaternions normalised); ValueError naming what is wrong."""
    from mof_core.rotation import quaternion_to_matrix

    names = _check_object_names(msg.names, len(msg.poses))
    if not msg.header.frame_id:
        raise ValueError("ObjectPoses header.frame_id is empty: the frame of the poses is unknown")
    poses = np.tile(np.eye(4), (len(names), 1, 1))
    if names:
        p = np.array([[m.position.x, m.position.y, m.position.z] for m in msg.poses], dtype=np.float64)
        q = np.array([[m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w] for m in msg.poses],
                     dtype=np.float64)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            bad = [n for n, pi, qi in zip(names, p, q) if not (np.all(np.isfinite(pi)) and np.all(np.isfinite(qi)))]
            raise ValueError(f"ObjectPoses pose of {bad[0]!r} is not finite")
        norms = np.linalg.norm(q, axis=1)
        if np.any(norms < 1e-9):
            raise ValueError(f"ObjectPoses orientation of {names[int(np.argmin(norms))]!r} has zero norm")
        poses[:, :3, :3] = quaternion_to_matrix(q, scalar_first=False)
        poses[:, :3, 3] = p
    return ObjectPosesData(stamp_to_ns(msg.header.stamp), str(msg.header.frame_id), names, poses)

