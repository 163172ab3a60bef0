"""Chunk decoding and scheduling: due times, replacement from the new chunk's first time on,
dropping the past, refusing bad / out-of-order / stale chunks without touching the queue."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from mof_core.action_space import ActionLayout
from mof_core.control.chunk import ActionChunkData, ChunkRejected, decode_chunk
from mof_core.control.config import SchedulerConfig
from mof_core.control.interpolation import slerp_matrices
from mof_core.control.scheduler import TargetQueue

# The queue tests use metres-apart targets (x = 0, 1, 2, ...) to make the arithmetic readable;
# the reach check has its own test with the default limit.
CFG = SchedulerConfig(max_target_distance_m=1000.0)
L20 = ActionLayout.bimanual()


def pose(x: float, yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = pin.exp3(np.array([0.0, 0.0, yaw]))
    T[:3, 3] = [x, 0.1, 1.0]
    return T


def make_chunk(stamp: float, x0: float, horizon: int = 8, dt: float = 0.2, layout: ActionLayout = L20) -> ActionChunkData:
    """Left x = x0 + i, right x = -(x0 + i), yaw 0.1 i; grippers i / horizon."""
    a = np.zeros((horizon, layout.dim))
    for i in range(horizon):
        for side, sign in (("left", 1.0), ("right", -1.0)):
            arm = layout.arm(side)
            T = pose(sign * (x0 + i), 0.1 * i)
            a[i, arm.position] = T[:3, 3]
            a[i, arm.rot_col1] = T[:3, 0]
            a[i, arm.rot_col2] = T[:3, 1]
            a[i, arm.gripper.start] = i / horizon
    return ActionChunkData(round(stamp * 1e9), dt, a, layout.channel_names)


def queue_with(*chunks_and_now: tuple[ActionChunkData, float]) -> TargetQueue:
    q = TargetQueue(CFG)
    for chunk, now in chunks_and_now:
        q.submit(decode_chunk(chunk, CFG), now)
    return q


def test_due_times_are_stamp_plus_i_dt() -> None:
    d = decode_chunk(make_chunk(10.0, 0.0, horizon=5, dt=0.25), CFG)
    np.testing.assert_allclose(d.times, 10.0 + 0.25 * np.arange(5))
    np.testing.assert_allclose(d.positions[:, 0, 0], np.arange(5.0))
    np.testing.assert_allclose(d.grippers[:, 1], np.arange(5) / 5)
    assert d.look_at is None


def test_decoding_gram_schmidts_non_orthonormal_columns() -> None:
    c = make_chunk(0.0, 0.0, horizon=3)
    a = np.asarray(c.actions).reshape(3, 20).copy()
    arm = L20.arm("left")
    a[:, arm.rot_col1] *= 1.3  # not unit
    a[:, arm.rot_col2] += 0.05 * a[:, arm.rot_col1]  # not orthogonal
    d = decode_chunk(dataclasses.replace(c, actions=a), CFG)
    for R in d.rotations[:, 0]:
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(d.rotations[:, 0, :, 0], a[:, arm.rot_col1] / np.linalg.norm(a[:, arm.rot_col1], axis=1, keepdims=True))


def test_real_layout_carries_the_look_at_point() -> None:
    c = make_chunk(0.0, 0.0, horizon=3, layout=ActionLayout.real())
    a = np.asarray(c.actions).reshape(3, 23).copy()
    a[:, 20:23] = [1.0, 2.0, 3.0]
    d = decode_chunk(dataclasses.replace(c, actions=a), CFG)
    assert d.look_at is not None
    np.testing.assert_allclose(d.look_at, np.tile([1.0, 2.0, 3.0], (3, 1)))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda c: dataclasses.replace(c, channel_names=tuple(reversed(c.channel_names))), "unknown channel layout"),
        (lambda c: dataclasses.replace(c, actions=np.zeros((c.horizon, 30)), channel_names=ActionLayout.bimanual(6).channel_names),
         "unknown channel layout"),
        (lambda c: dataclasses.replace(c, actions=c.actions[:1]), "horizon 1 outside"),
        (lambda c: dataclasses.replace(c, actions=np.tile(c.actions[:1], (CFG.max_horizon + 1, 1))), r"horizon 1025 outside \[2, 1024\]"),
        (lambda c: dataclasses.replace(c, dt=5.0), "max_action_dt_s"),
        (lambda c: dataclasses.replace(c, frame_id="odom"), "frame_id"),
        (lambda c: dataclasses.replace(c, actions=np.zeros_like(c.actions)), "rotation"),
        (lambda c: dataclasses.replace(c, actions=np.where(np.arange(20) == 18, 1.3, c.actions)), "gripper"),
    ],
)
def test_chunks_this_controller_cannot_execute_are_refused_naming_the_problem(change, message: str) -> None:  # type: ignore[no-untyped-def]
    """Valid chunks (tests/control/test_chunk.py covers invalid ones) that decoding refuses."""
    chunk = change(make_chunk(0.0, 0.0))
    with pytest.raises(ChunkRejected, match=message):
        decode_chunk(chunk, CFG)


def test_a_new_chunk_replaces_the_queue_from_its_first_time_on() -> None:
    q = queue_with((make_chunk(0.0, 0.0), 0.0))  # actions at 0.0 .. 1.4, x = 0..7
    q.submit(decode_chunk(make_chunk(0.5, 100.0), CFG), 0.45)  # actions at 0.5 .. 1.9, x = 100..107
    # past dropped except the newest one at or before now (0.4, x = 2); then the new chunk
    np.testing.assert_allclose(q.times, np.concatenate([[0.4], 0.5 + 0.2 * np.arange(8)]), atol=1e-12)
    np.testing.assert_allclose(q.positions[:, 0, 0], np.concatenate([[2.0], 100.0 + np.arange(8)]))
    assert q.newest_stamp == 0.5


def test_old_actions_before_the_new_chunk_stay_when_not_yet_past() -> None:
    q = queue_with((make_chunk(1.0, 0.0), 1.0))
    q.submit(decode_chunk(make_chunk(1.5, 50.0), CFG), 1.05)  # stamp ahead of now by 0.45 s
    np.testing.assert_allclose(q.times[:3], [1.0, 1.2, 1.4], atol=1e-12)
    np.testing.assert_allclose(q.positions[:4, 0, 0], [0.0, 1.0, 2.0, 50.0])


def test_refused_chunks_leave_the_queue_unchanged() -> None:
    q = queue_with((make_chunk(2.0, 0.0), 2.0))
    before = (q.times.copy(), q.positions.copy(), q.newest_stamp)
    for chunk, now, message in [
        (make_chunk(1.9, 9.0), 2.1, "out-of-order"),
        (make_chunk(2.0, 9.0), 2.1, "out-of-order"),
        (make_chunk(2.05, 9.0), 2.05 + CFG.chunk_timeout_s + 0.1, "stale"),
        (make_chunk(3.0, 9.0), 3.0 - CFG.future_tolerance_s - 0.1, "future"),
        (make_chunk(2.5, 9.0, horizon=2, dt=0.2), 4.0, "in the past"),
    ]:
        with pytest.raises(ChunkRejected, match=message):
            q.submit(decode_chunk(chunk, CFG), now)
        np.testing.assert_array_equal(q.times, before[0])
        np.testing.assert_array_equal(q.positions, before[1])
        assert q.newest_stamp == before[2]


def test_sample_interpolates_linearly_and_on_so3() -> None:
    q = queue_with((make_chunk(0.0, 0.0), 0.0))
    for now in np.linspace(0.0, 1.4, 57):
        p, R, g, look = q.sample_parts(now)
        i = min(int(now / 0.2 + 1e-9), 6)
        s = (now - 0.2 * i) / 0.2
        assert p[0, 0] == pytest.approx(i + s, abs=1e-9)
        assert p[1, 0] == pytest.approx(-(i + s), abs=1e-9)
        np.testing.assert_allclose(R[0], slerp_matrices(pose(i, 0.1 * i)[:3, :3], pose(i + 1, 0.1 * (i + 1))[:3, :3], s), atol=1e-6)
        assert pin.log3(R[0])[2] == pytest.approx(0.1 * (i + s), abs=1e-6)
        assert g[0] == pytest.approx((i + s) / 8, abs=1e-6)
    assert np.all(np.isnan(look))  # no look-at in the 20-D layout


def test_sample_holds_the_ends() -> None:
    q = queue_with((make_chunk(1.0, 0.0), 1.0))
    assert q.sample_parts(0.5)[0][0, 0] == pytest.approx(0.0)
    p, R, _, _ = q.sample_parts(10.0)
    assert p[0, 0] == pytest.approx(7.0)
    q.drop_past(10.0)
    assert len(q) == 1 and q.last_time == pytest.approx(2.4)
    p2, R2, _, _ = q.sample_parts(10.0)
    assert p2[0, 0] == pytest.approx(7.0)
    np.testing.assert_allclose(R2, R, atol=1e-12)


def test_clear_keeps_refusing_older_chunks() -> None:
    q = queue_with((make_chunk(2.0, 0.0), 2.0))
    q.clear()
    assert len(q) == 0
    with pytest.raises(ChunkRejected, match="out-of-order"):
        q.submit(decode_chunk(make_chunk(1.0, 0.0), CFG), 2.0)


def test_slightly_out_of_range_grippers_are_clipped() -> None:
    c = make_chunk(0.0, 0.0, horizon=3)
    a = np.asarray(c.actions).reshape(3, 20).copy()
    a[:, 18] = [-0.1, 0.5, 1.2]
    d = decode_chunk(dataclasses.replace(c, actions=a), CFG)
    np.testing.assert_allclose(d.grippers[:, 0], [0.0, 0.5, 1.0])


def test_targets_out_of_reach_are_refused() -> None:
    near = make_chunk(0.0, 0.0, horizon=3)  # x up to 2 m: within the default 3 m
    decode_chunk(near, SchedulerConfig())
    with pytest.raises(ChunkRejected, match="max_target_distance_m"):
        decode_chunk(make_chunk(0.0, 40.0, horizon=3), SchedulerConfig())
