"""sim_bridge.scripted: interpolation math, the 20-D action layout, and that the recorded
action of each step is the target the tracked robot is at then (action i ↔ time t_i), one step
per action period of sim time."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mof_core.action_space import ActionLayout
from sim_bridge.scripted import ACTION_DT, ScriptedDemo, Waypoint, interpolate_pose, make_action, min_jerk


def test_min_jerk_profile() -> None:
    assert min_jerk(0.0) == 0.0 and min_jerk(1.0) == 1.0 and min_jerk(0.5) == pytest.approx(0.5)
    s = [min_jerk(t) for t in np.linspace(0, 1, 50)]
    assert all(b >= a for a, b in itertools.pairwise(s))


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 1.0))
def test_interpolate_pose_endpoints_and_geodesic(seed, s) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    a, b = np.eye(4), np.eye(4)
    a[:3, :3], b[:3, :3] = Rotation.random(2, random_state=seed).as_matrix()
    a[:3, 3], b[:3, 3] = rng.normal(size=3), rng.normal(size=3)
    assert np.allclose(interpolate_pose(a, b, 0.0), a) and np.allclose(interpolate_pose(a, b, 1.0), b)
    mid = interpolate_pose(a, b, s)
    assert np.allclose(mid[:3, :3] @ mid[:3, :3].T, np.eye(3), atol=1e-9)
    angle = Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude()
    assert Rotation.from_matrix(a[:3, :3].T @ mid[:3, :3]).magnitude() == pytest.approx(s * angle, abs=1e-6)


def test_action_layout_is_the_canonical_20d() -> None:
    layout = ActionLayout.bimanual()
    left, right = np.eye(4), np.eye(4)
    left[:3, 3], right[:3, 3] = [1, 2, 3], [4, 5, 6]
    right[:3, :3] = Rotation.from_rotvec([0, 0, 0.5]).as_matrix()
    action = make_action(left, right, (0.25, 0.75))
    assert action.shape == (layout.dim,) == (20,)
    arm_l, arm_r = layout.arm("left"), layout.arm("right")
    assert np.allclose(action[arm_l.position], [1, 2, 3]) and np.allclose(action[arm_r.position], [4, 5, 6])
    assert np.allclose(action[arm_r.rot_col1], right[:3, 0]) and np.allclose(action[arm_r.rot_col2], right[:3, 1])
    assert action[arm_l.gripper][0] == 0.25 and action[arm_r.gripper][0] == 0.75


def test_waypoint_validation() -> None:
    with pytest.raises(ValueError, match="duration"):
        Waypoint(0.05)
    with pytest.raises(ValueError, match="4x4"):
        Waypoint(1.0, left=np.eye(3))


@pytest.mark.parametrize("task", ["lift_tray", "serving"])
def test_recorded_actions_are_the_targets_of_their_own_step(task, make_env) -> None:  # type: ignore[no-untyped-def]
    env = make_env(task)
    env.reset(seed=2)
    t_start = env.time
    record = ScriptedDemo(env).run(seed=2, record=True, images=False)
    ep = record.arrays()
    n = record.length
    # One recorded step per action period of simulated time, and the whole plan recorded.
    assert env.time - t_start == pytest.approx(n * ACTION_DT, abs=1e-6)
    assert 0.8 * env.task.time_limit <= n * ACTION_DT <= env.task.time_limit
    assert record.peak_wrist_force > 0.5  # the hands carry something: the sensor is read
    assert {k: v.shape[0] for k, v in ep.items()} == dict.fromkeys(ep, n)
    assert ep["action"].shape == (n, 20) and ep["ee_left"].shape == (n, 4, 4) and ep["joint_pos"].shape == (n, 22)
    assert all(ep[f"objects/{name}"].shape == (n, 4, 4) for name in env.task.objects)
    # Achieved tool-centre position in the odometry frame at step k vs the target for t_k.
    errors = []
    for k in range(n):
        achieved = ep["base_pose"][k] @ ep["ee_left"][k]
        errors.append(np.linalg.norm(achieved[:3, 3] - ep["action"][k, 0:3]))
        achieved = ep["base_pose"][k] @ ep["ee_right"][k]
        errors.append(np.linalg.norm(achieved[:3, 3] - ep["action"][k, 9:12]))
    assert np.median(errors) < 0.01 and np.percentile(errors, 95) < 0.03, (np.median(errors), max(errors))
    # Rotation columns of the actions are orthonormal (clean targets).
    c1, c2 = ep["action"][:, 3:6], ep["action"][:, 6:9]
    assert np.allclose(np.linalg.norm(c1, axis=1), 1, atol=1e-5) and np.allclose((c1 * c2).sum(1), 0, atol=1e-5)
