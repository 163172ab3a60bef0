"""The odometry history interpolates base poses at a chunk's stamp and refuses what it lacks."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from mof_core.control.odom_history import OdomHistory


def pose(t: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = pin.exp3(np.array([0.0, 0.0, 0.5 * t]))
    T[:3, 3] = [t, 2 * t, 0.0]
    return T


def test_lookup_interpolates_between_samples() -> None:
    h = OdomHistory(span_s=5.0, tolerance_s=0.05)
    for i in range(100):
        h.append(0.01 * i, pose(0.01 * i))
    for t in (0.0, 0.123, 0.5, 0.987, 0.99):
        np.testing.assert_allclose(h.lookup(t), pose(t), atol=1e-9)
    np.testing.assert_allclose(h.lookup(1.02), pose(0.99), atol=1e-12)  # within tolerance: nearest
    with pytest.raises(LookupError, match="newest"):
        h.lookup(1.2)
    with pytest.raises(LookupError, match="starts"):
        h.lookup(-0.5)


def test_span_is_kept_and_compaction_is_invisible() -> None:
    h = OdomHistory(span_s=1.0, tolerance_s=0.0, max_rate_hz=100.0)
    for i in range(2000):  # many compactions
        h.append(0.01 * i, pose(0.01 * i))
    assert 100 <= len(h) <= 103
    np.testing.assert_allclose(h.lookup(19.5), pose(19.5), atol=1e-9)
    with pytest.raises(LookupError):
        h.lookup(18.0)
    assert h.latest_time == pytest.approx(19.99)


def test_out_of_order_and_empty() -> None:
    h = OdomHistory(span_s=1.0, tolerance_s=0.0)
    with pytest.raises(LookupError, match="no odometry"):
        h.lookup(0.0)
    h.append(1.0, pose(1.0))
    with pytest.raises(ValueError, match="not after"):
        h.append(1.0, pose(1.0))


def test_deviation_from_earliest_is_the_largest_distance_and_angle_of_the_stored_poses() -> None:
    rng = np.random.default_rng(7)
    h = OdomHistory(span_s=0.2, tolerance_s=0.05)
    assert h.deviation_from_earliest() == (0.0, 0.0)
    poses = []
    for i in range(60):  # the span keeps the last ~21: the earliest stored one is the reference
        T = np.eye(4)
        T[:3, :3] = pin.exp3(rng.normal(scale=0.3, size=3))
        T[:3, 3] = rng.normal(size=3)
        poses.append(T)
        h.append(0.01 * i, T)
    kept = [p for i, p in enumerate(poses) if 0.01 * i >= h.earliest_time - 1e-12]
    np.testing.assert_array_equal(h.earliest_pose(), kept[0])
    distance, angle = h.deviation_from_earliest()
    assert distance == pytest.approx(max(np.linalg.norm(p[:3, 3] - kept[0][:3, 3]) for p in kept), rel=1e-12)
    # the angle against Pinocchio's log map, ‖log(R₀ᵀRᵢ)‖
    assert angle == pytest.approx(max(np.linalg.norm(pin.log3(kept[0][:3, :3].T @ p[:3, :3])) for p in kept), abs=1e-7)
    still = OdomHistory(span_s=1.0, tolerance_s=0.05)
    for i in range(10):
        still.append(0.01 * i, poses[0])
    assert still.deviation_from_earliest() == pytest.approx((0.0, 0.0), abs=1e-7)
    with pytest.raises(LookupError):
        _ = OdomHistory(span_s=1.0, tolerance_s=0.05).earliest_time
