"""mof_ros.messages: every conversion round-trips, and bad messages are refused by name."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mof_core.control.chunk import ActionChunkData
from mof_ros import messages as m

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=32)
stamps = st.integers(0, 2**62)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


@given(stamps)
def test_stamp_round_trip_is_exact(ns: int) -> None:
    stamp = m.ns_to_stamp(ns)
    assert 0 <= stamp.nanosec < 1_000_000_000
    assert m.stamp_to_ns(stamp) == ns


def test_negative_stamp_is_refused() -> None:
    with pytest.raises(ValueError, match="stamp_ns"):
        m.ns_to_stamp(-1)


@settings(max_examples=200)
@given(st.integers(0, 2**32 - 1))
def test_quaternion_matrix_round_trip(seed: int) -> None:
    rot = _random_rotation(np.random.default_rng(seed))
    q = m.matrix_to_quaternion_xyzw(rot)
    assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(m.quaternion_xyzw_to_matrix(q), rot, atol=1e-10)


def test_quaternion_convention_is_xyzw() -> None:
    # 90 degrees about z: (x, y, z, w) = (0, 0, sin 45, cos 45); maps x to y.
    rz = m.quaternion_xyzw_to_matrix([0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    np.testing.assert_allclose(rz @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # near-180-degree rotations take the non-trace pivots
    for axis in np.eye(3):
        rot = m.quaternion_xyzw_to_matrix([*axis, 1e-9])
        np.testing.assert_allclose(m.quaternion_xyzw_to_matrix(m.matrix_to_quaternion_xyzw(rot)), rot, atol=1e-9)


def test_zero_quaternion_is_refused() -> None:
    with pytest.raises(ValueError, match="zero norm"):
        m.quaternion_xyzw_to_matrix([0, 0, 0, 0])


def _chunk(actions: np.ndarray, names: list[str], dt: float = 0.2, ns: int = 0, frame_id: str = "base") -> ActionChunkData:
    return ActionChunkData(ns, dt, actions, tuple(names), frame_id)


@given(
    arrays(np.float32, st.tuples(st.integers(1, 20), st.integers(1, 12)), elements=finite),
    st.floats(1e-3, 1.0),
    stamps,
)
def test_action_chunk_round_trip(actions: np.ndarray, dt: float, ns: int) -> None:
    names = [f"c{i}" for i in range(actions.shape[1])]
    chunk = _chunk(actions, names, dt, ns)
    msg = m.action_chunk_to_msg(chunk)
    assert (msg.horizon, msg.action_dim) == actions.shape
    assert m.stamp_to_ns(msg.header.stamp) == ns and msg.header.frame_id == "base"
    data = m.action_chunk_from_msg(msg)
    assert data == chunk  # every field, the float32 actions bitwise
    np.testing.assert_array_equal(data.actions, actions.astype(np.float64))
    assert data.stamp_ns == ns and data.dt == dt


def test_action_chunk_row_major_layout() -> None:
    actions = np.arange(6, dtype=np.float32).reshape(2, 3)
    msg = m.action_chunk_to_msg(_chunk(actions, ["a", "b", "c"]))
    assert list(msg.actions) == [0, 1, 2, 3, 4, 5]


def test_action_chunk_bad_messages_are_named() -> None:
    """The checks are ActionChunkData's (tests/control/test_chunk.py has them all): a message
    reaches them field by field."""
    good = _chunk(np.zeros((4, 3)), ["a", "b", "c"])
    msg = m.action_chunk_to_msg(good)
    msg.horizon = 5
    with pytest.raises(ValueError, match="horizon\\*action_dim"):
        m.action_chunk_from_msg(msg)
    msg = m.action_chunk_to_msg(good)
    msg.header.frame_id = ""
    with pytest.raises(ValueError, match=r"header\.frame_id"):
        m.action_chunk_from_msg(msg)
    msg = m.action_chunk_to_msg(good)
    msg.channel_names = ["a", "b"]
    with pytest.raises(ValueError, match="channel_names"):
        m.action_chunk_from_msg(msg)
    msg = m.action_chunk_to_msg(good)
    msg.actions[4] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        m.action_chunk_from_msg(msg)
    msg = m.action_chunk_to_msg(good)
    msg.dt = 0.0
    with pytest.raises(ValueError, match="dt"):
        m.action_chunk_from_msg(msg)
    with pytest.raises(ValueError, match="stamp_ns must be >= 0"):
        m.action_chunk_to_msg(dataclasses.replace(good, stamp_ns=-1))


def test_action_chunk_has_one_frame_field_and_documents_the_channel_names() -> None:
    """header.frame_id is the chunk's frame (no second, top-level frame_id that could disagree)."""
    from mof_msgs.msg import ActionChunk

    from mof_core.action_space import ActionLayout
    from mof_ros.recorder import message_definition

    assert "frame_id" not in ActionChunk.get_fields_and_field_types()
    msg = m.action_chunk_to_msg(_chunk(np.zeros((2, 3)), ["a", "b", "c"], frame_id="world"))
    assert m.action_chunk_from_msg(msg).frame_id == "world"  # what the controller then refuses
    names = ActionLayout.bimanual().channel_names
    own = message_definition("mof_msgs/msg/ActionChunk").split("=" * 80)[0]
    assert names[0] in own and names[-1] in own and "left_pos_x" not in own and "head_look_x" not in own


@given(st.integers(1, 20), st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_router_weights_late_phase_mean(steps: int, experts: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(steps, experts))
    per_step = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    names = [f"e{i}" for i in range(experts)]
    msg = m.router_weights_to_msg(per_step, names, "router", 123)
    data = m.router_weights_from_msg(msg)
    late = per_step[-min(4, steps) :].mean(axis=0)
    np.testing.assert_allclose(data.weights, late, atol=1e-6)
    assert abs(data.weights.sum() - 1) < 1e-5
    np.testing.assert_allclose(data.per_step, per_step, atol=1e-6)
    assert data.expert_names == tuple(names) and msg.steps == steps and data.stamp_ns == 123


def test_late_phase_ignores_early_steps() -> None:
    per_step = np.array([[1.0, 0.0]] * 12 + [[0.0, 1.0]] * 4)
    np.testing.assert_allclose(m.late_phase_mean(per_step), [0.0, 1.0])


def test_router_weights_bad_inputs_are_named() -> None:
    with pytest.raises(ValueError, match="sum to 1"):
        m.router_weights_to_msg(np.array([[0.5, 0.6]]), ["a", "b"], "router", 0)
    with pytest.raises(ValueError, match="expert_names"):
        m.router_weights_to_msg(np.array([[0.5, 0.5]]), ["a"], "router", 0)
    with pytest.raises(ValueError, match="mode"):
        m.router_weights_to_msg(np.array([[0.5, 0.5]]), ["a", "b"], "bogus", 0)
    msg = m.router_weights_to_msg(np.array([[0.5, 0.5]]), ["a", "b"], "uniform", 0)
    msg.steps = 3
    with pytest.raises(ValueError, match="per_step"):
        m.router_weights_from_msg(msg)


def test_joint_state_round_trip_and_lookup() -> None:
    names = ["a", "b", "c"]
    msg = m.joint_state_to_msg(names, [1.0, 2.0, 3.0], [0.1, 0.2, 0.3], 5)
    data = m.joint_state_from_msg(msg)
    np.testing.assert_array_equal(data.positions(["c", "a"]), [3.0, 1.0])
    np.testing.assert_array_equal(data.velocities(["b"]), [0.2])
    with pytest.raises(KeyError, match="'z'"):
        data.positions(["a", "z"])
    no_vel = m.joint_state_from_msg(m.joint_state_to_msg(names, [1.0, 2.0, 3.0], None, 5))
    with pytest.raises(KeyError, match="no velocities"):
        no_vel.velocities(["a"])


def test_joint_state_bad_inputs_are_named() -> None:
    msg = m.joint_state_to_msg(["a", "b"], [1.0, 2.0], None, 0)
    msg.position = [1.0]
    with pytest.raises(ValueError, match="positions"):
        m.joint_state_from_msg(msg)
    msg = m.joint_state_to_msg(["a", "a"], [1.0, 2.0], None, 0)
    with pytest.raises(ValueError, match="duplicates"):
        m.joint_state_from_msg(msg)
    msg = m.joint_state_to_msg(["a", "b"], [1.0, float("nan")], None, 0)
    with pytest.raises(ValueError, match="non-finite"):
        m.joint_state_from_msg(msg)


@settings(max_examples=50)
@given(st.integers(0, 2**32 - 1), stamps)
def test_odometry_round_trip(seed: int, ns: int) -> None:
    rng = np.random.default_rng(seed)
    pose = np.eye(4)
    pose[:3, :3] = _random_rotation(rng)
    pose[:3, 3] = rng.normal(size=3)
    lin, ang = rng.normal(size=3), rng.normal(size=3)
    data = m.odometry_from_msg(m.odometry_to_msg(pose, lin, ang, ns))
    np.testing.assert_allclose(data.pose, pose, atol=1e-10)
    np.testing.assert_allclose(data.linear_velocity, lin)
    np.testing.assert_allclose(data.angular_velocity, ang)
    assert (data.frame_id, data.child_frame_id, data.stamp_ns) == ("odom", "base", ns)


def test_odometry_refuses_a_non_rotation() -> None:
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="rotation"):
        m.odometry_to_msg(bad, [0, 0, 0], [0, 0, 0], 0)


@given(arrays(np.uint8, st.tuples(st.integers(1, 9), st.integers(1, 9), st.just(3))))
def test_image_round_trip(rgb: np.ndarray) -> None:
    msg = m.image_to_msg(rgb, 7, "head")
    assert msg.encoding == "rgb8" and msg.step == 3 * rgb.shape[1]
    np.testing.assert_array_equal(m.image_from_msg(msg), rgb)


def test_image_bgr_and_row_padding() -> None:
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    msg = m.image_to_msg(rgb, 0)
    msg.encoding = "bgr8"
    padded = np.zeros((2, 12), dtype=np.uint8)
    padded[:, :9] = rgb[:, :, ::-1].reshape(2, 9)
    msg.step = 12
    msg.data = padded.tobytes()
    np.testing.assert_array_equal(m.image_from_msg(msg), rgb)


def test_image_bad_inputs_are_named() -> None:
    msg = m.image_to_msg(np.zeros((2, 2, 3), np.uint8), 0)
    msg.encoding = "16UC1"
    with pytest.raises(ValueError, match="16UC1"):
        m.image_from_msg(msg)
    msg = m.image_to_msg(np.zeros((2, 2, 3), np.uint8), 0)
    msg.height = 3
    with pytest.raises(ValueError, match="height\\*step"):
        m.image_from_msg(msg)


def test_wrench_round_trip() -> None:
    ns, w = m.wrench_from_msg(m.wrench_to_msg([1, 2, 3], [4, 5, 6], 9, "left_ee"))
    assert ns == 9
    np.testing.assert_array_equal(w, [1, 2, 3, 4, 5, 6])


def test_pointcloud_round_trip_drops_points_without_depth() -> None:
    xyz = np.array([[1, 2, 3], [np.nan, 0, 0], [4, 5, 6]], dtype=np.float32)
    ns, frame, got = m.pointcloud_from_msg(m.pointcloud_to_msg(xyz, 11, "base"))
    assert (ns, frame) == (11, "base")
    np.testing.assert_array_equal(got, xyz[[0, 2]])


def test_pointcloud_with_extra_fields_and_bad_layouts() -> None:
    from sensor_msgs.msg import PointField

    # x y z rgb: 16-byte points, organized 2x2
    pts = np.arange(16, dtype=np.float32).reshape(4, 4)
    msg = m.pointcloud_to_msg(np.zeros((4, 3)), 0, "base")
    msg.height, msg.width, msg.point_step, msg.row_step = 2, 2, 16, 32
    msg.fields = [*msg.fields, PointField(name="rgb", offset=12, datatype=7, count=1)]
    msg.data = pts.tobytes()
    np.testing.assert_array_equal(m.pointcloud_from_msg(msg)[2], pts[:, :3])
    msg.fields = msg.fields[1:]
    with pytest.raises(ValueError, match="x, y, z"):
        m.pointcloud_from_msg(msg)
    msg = m.pointcloud_to_msg(np.zeros((4, 3)), 0, "base")
    msg.width = 5
    with pytest.raises(ValueError, match="bytes"):
        m.pointcloud_from_msg(msg)


def test_object_poses_round_trip_and_match_scipy() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, :3] = Rotation.random(3, random_state=5).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(3, 3))
    msg = m.object_poses_to_msg(["cup", "plate", "table"], poses, 1_500_000_000, "base")
    assert msg.header.frame_id == "base" and list(msg.names) == ["cup", "plate", "table"]
    o = msg.poses[1].orientation  # ROS order x, y, z, w, as scipy's
    np.testing.assert_allclose(np.abs([o.x, o.y, o.z, o.w] @ Rotation.from_matrix(poses[1, :3, :3]).as_quat()), 1.0, atol=1e-12)
    back = m.object_poses_from_msg(msg)
    assert back.stamp_ns == 1_500_000_000 and back.frame_id == "base" and back.names == ("cup", "plate", "table")
    np.testing.assert_allclose(back.poses, poses, atol=1e-12)
    empty = m.object_poses_from_msg(m.object_poses_to_msg([], np.zeros((0, 4, 4)), 0))
    assert empty.names == () and empty.poses.shape == (0, 4, 4)


def test_object_poses_bad_inputs_are_named() -> None:
    good = m.object_poses_to_msg(["tray"], np.eye(4)[None], 0)
    with pytest.raises(ValueError, match="1 names but 2 poses"):
        m.object_poses_to_msg(["tray"], np.tile(np.eye(4), (2, 1, 1)), 0)
    with pytest.raises(ValueError, match="distinct"):
        m.object_poses_to_msg(["tray", "tray"], np.tile(np.eye(4), (2, 1, 1)), 0)
    sheared = np.eye(4)[None].copy()
    sheared[0, 0, 1] = 0.5
    with pytest.raises(ValueError, match="'tray'"):
        m.object_poses_to_msg(["tray"], sheared, 0)
    msg = m.object_poses_to_msg(["tray"], np.eye(4)[None], 0)
    msg.poses[0].position.x = float("nan")
    with pytest.raises(ValueError, match="'tray' is not finite"):
        m.object_poses_from_msg(msg)
    msg = m.object_poses_to_msg(["tray"], np.eye(4)[None], 0)
    msg.poses[0].orientation.w = 0.0
    with pytest.raises(ValueError, match="zero norm"):
        m.object_poses_from_msg(msg)
    good.header.frame_id = ""
    with pytest.raises(ValueError, match="frame_id"):
        m.object_poses_from_msg(good)
    good.header.frame_id = "base"
    good.names = ["tray", "cup"]
    with pytest.raises(ValueError, match="2 names but 1 poses"):
        m.object_poses_from_msg(good)
