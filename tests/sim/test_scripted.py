"""sim_bridge.scripted: interpolation math, the 20-D action layout, and what a demonstration
records when the scripted policy is executed by the controller (`ClosedLoop`, as `mof demos`):
the whole plan, one step per action period of sim time."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mof_core.action_space import ActionLayout
from sim_bridge.closed_loop import ClosedLoop, ClosedLoopConfig
from sim_bridge.scripted import ACTION_DT, Waypoint, interpolate_pose, make_action, min_jerk
from sim_bridge.scripted_policy import ScriptedPolicy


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
def test_a_recorded_demonstration_is_the_whole_plan_one_step_per_action_period(task, make_env) -> None:  # type: ignore[no-untyped-def]
    """What `mof demos` records (the scripted policy executed by the controller until the script
    ends): one step per action period of sim time, every step of the plan and no more, every key
    on every step, clean targets. That each action is where the tool centre arrives is checked in
    test_closed_loop (lift_tray) and test_demos_cli (serving, the base driving)."""
    env = make_env(task)
    policy = ScriptedPolicy(task, action_dt=ACTION_DT)
    config = ClosedLoopConfig(action_dt=ACTION_DT, zero_latency=True, stop_on_success=False, stop_when_finished=True,
                              record=True)  # fmt: skip
    result = ClosedLoop(task, policy, config, env=env).run_episode(2)
    assert result.success and not result.guard_latched, result.to_dict()
    ep = result.arrays()
    n = ep["action"].shape[0]
    # One recorded step per action period of simulated time, and the whole plan recorded: the
    # script ends on step n, not on step n - 1.
    assert result.duration_s == pytest.approx(n * ACTION_DT, abs=1e-6)
    assert policy.cursor.finished(n) and not policy.cursor.finished(n - 1)
    assert 0.8 * env.task.time_limit <= n * ACTION_DT <= env.task.time_limit
    assert result.peak_wrist_force_n > 0.5  # the hands carry something: the sensor is read
    assert {k: v.shape[0] for k, v in ep.items()} == dict.fromkeys(ep, n)
    assert ep["action"].shape == (n, 20) and ep["ee_left"].shape == (n, 4, 4) and ep["joint_pos"].shape == (n, 22)
    assert all(ep[f"objects/{name}"].shape == (n, 4, 4) for name in env.task.objects)
    # Rotation columns of the actions are orthonormal (clean targets, also after the move from
    # the base frame of their chunk into the odometry frame).
    for arm in ActionLayout.bimanual().arms:
        c1, c2 = ep["action"][:, arm.rot_col1], ep["action"][:, arm.rot_col2]
        assert np.allclose(np.linalg.norm(c1, axis=1), 1, atol=1e-5) and np.allclose(np.linalg.norm(c2, axis=1), 1, atol=1e-5)
        assert np.allclose((c1 * c2).sum(1), 0, atol=1e-5), arm
