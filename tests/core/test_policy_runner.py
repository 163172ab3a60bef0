"""mof_core.policy_runner: a real (tiny, untrained) MoF policy behind the policy node's core logic."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mof_core import robot_model as rm
from mof_core.obs_history import ObservationError
from mof_core.policy_runner import CheckpointMismatchError, PolicyOutputError, PolicyRunner, RunnerConfig
from mof_core.proprio import ProprioceptionModel

S = 1_000_000_000
JOINTS = rm.ACTUATED_JOINTS + rm.WHEEL_JOINTS + rm.GRIPPER_JOINTS


def _policy(**changes):  # type: ignore[no-untyped-def]
    from mof_core.normalizer import FrameNormalizer
    from mof_core.policy import build_policy, preset

    torch.manual_seed(0)
    config = preset("tiny", **changes)
    policy = build_policy(config)
    rng = np.random.default_rng(0)
    layout = config.action_layout
    normalizer = FrameNormalizer.fit(layout, {f: rng.uniform(-0.5, 0.5, (64, layout.dim)) for f in config.frames_needed})
    policy.set_normalizer(normalizer)
    return policy.eval()


@pytest.fixture(scope="module")
def policy():  # type: ignore[no-untyped-def]
    torch.set_num_threads(1)
    return _policy()


@pytest.fixture(scope="module")
def proprio() -> ProprioceptionModel:
    return ProprioceptionModel()


def _feed(runner: PolicyRunner, t0: float, t1: float, base_x: float = 0.0) -> np.ndarray:
    """100 Hz joint states (the arms moving with time) and odometry from t0 to t1 (s)."""
    q = np.array([rm.HOME_POSITIONS.get(n, 0.0) for n in JOINTS])
    arm = np.array([n.startswith("left_arm") for n in JOINTS], dtype=float)
    for t in np.arange(t0, t1 + 1e-9, 0.01):
        runner.add_joint_state(round(t * S), JOINTS, q + 0.1 * t * arm)
        pose = np.eye(4)
        pose[0, 3] = base_x + 0.1 * t
        runner.add_base_pose(round(t * S), pose)
    return q


def test_plan_gives_a_chunk_at_the_newest_observation(policy, proprio) -> None:  # type: ignore[no-untyped-def]
    runner = PolicyRunner(policy, RunnerConfig(replan_period=0.8), proprio)
    assert not runner.due(0)
    _feed(runner, 0.0, 1.0)
    assert runner.due(S)
    chunk = runner.plan(S)
    assert chunk.stamp_ns == S
    assert chunk.actions.shape == (policy.config.horizon, 20) and np.all(np.isfinite(chunk.actions))
    assert chunk.channel_names == tuple(policy.layout.channel_names)
    assert chunk.router_per_step.shape == (policy.config.scheduler.num_inference_steps, 4)
    np.testing.assert_allclose(chunk.router_per_step.sum(axis=1), 1.0, atol=1e-5)
    assert chunk.expert_names == ("base_rel", "left", "right", "rel_traj") and chunk.mode == "router"
    assert chunk.latency_s > 0


def test_observation_is_forward_kinematics_of_the_aligned_joint_states(policy, proprio) -> None:  # type: ignore[no-untyped-def]
    runner = PolicyRunner(policy, RunnerConfig(), proprio)
    q = _feed(runner, 0.0, 1.0)
    window, _ = runner.window(S)
    obs = runner.observation(window)
    assert set(obs) == set(policy.config.obs_keys)
    assert obs["ee_left"].shape == (1, 2, 4, 4)
    arm = np.array([n.startswith("left_arm") for n in JOINTS], dtype=float)
    for k, t in enumerate((0.8, 1.0)):  # steps 0.2 s apart, ending at the newest observation
        left, right = proprio.ee_poses(JOINTS, q + 0.1 * t * arm)
        np.testing.assert_allclose(obs["ee_left"][0, k], left, atol=1e-5)
        np.testing.assert_allclose(obs["ee_right"][0, k], right, atol=1e-5)
        np.testing.assert_allclose(obs["base_pose"][0, k, 0, 3], 0.1 * t, atol=1e-6)


def test_chunks_are_replan_period_apart_in_robot_time(policy, proprio) -> None:  # type: ignore[no-untyped-def]
    runner = PolicyRunner(policy, RunnerConfig(replan_period=0.8), proprio)
    _feed(runner, 0.0, 1.0)
    assert runner.accept(runner.plan(S))
    assert not runner.due(S)
    _feed(runner, 1.01, 1.7)
    assert not runner.due(round(1.7 * S))
    _feed(runner, 1.71, 1.8)
    assert runner.due(round(1.8 * S))
    # stale observations: still due (the node retries and says why), but planning refuses
    assert runner.due(round(3.0 * S))
    with pytest.raises(ObservationError, match="too old"):
        runner.plan(round(3.0 * S))
    # a sim reset rewinds the clock: a chunk is due at once, and it is planned from the new episode only
    _feed(runner, 0.0, 0.3, base_x=5.0)
    assert runner.due(round(0.3 * S))
    chunk = runner.plan(round(0.3 * S))
    assert chunk.stamp_ns == round(0.3 * S)


def test_a_chunk_planned_before_a_reset_is_dropped(policy, proprio) -> None:  # type: ignore[no-untyped-def]
    runner = PolicyRunner(policy, RunnerConfig(), proprio)
    _feed(runner, 0.0, 1.0)
    chunk = runner.plan(S)
    runner.reset()
    assert not runner.accept(chunk)
    assert not runner.due(S)  # the history is empty after the reset
    with pytest.raises(ObservationError, match="no 'joint_states' observation"):
        runner.plan(S)


def test_missing_and_stale_observations_give_no_chunk(policy, proprio) -> None:  # type: ignore[no-untyped-def]
    runner = PolicyRunner(policy, RunnerConfig(max_obs_age=0.5), proprio)
    for t in np.arange(0.0, 1.0, 0.01):
        runner.add_joint_state(round(t * S), JOINTS, np.zeros(len(JOINTS)))
    with pytest.raises(ObservationError, match="'odom'"):
        runner.plan(S)
    _feed(runner, 0.0, 1.0)
    with pytest.raises(ObservationError, match="too old"):
        runner.plan(3 * S)
    with pytest.raises(ObservationError, match="lacks joints"):
        runner.add_joint_state(S, JOINTS[:-1], np.zeros(len(JOINTS) - 1))


def test_a_checkpoint_that_does_not_fit_is_refused(policy, proprio) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(CheckpointMismatchError, match="exceeds the chunk duration"):
        PolicyRunner(policy, RunnerConfig(replan_period=10.0), proprio)
    names = list(policy.layout.channel_names)
    with pytest.raises(CheckpointMismatchError, match="does not fit the expected layout"):
        PolicyRunner(policy, RunnerConfig(), proprio, expected_channels=[*names, "look_at.x"])
    with pytest.raises(CheckpointMismatchError, match="no action layout"):
        PolicyRunner(object(), RunnerConfig(), proprio)


def test_non_finite_policy_output_is_refused(proprio) -> None:  # type: ignore[no-untyped-def]
    broken = _policy()
    with torch.no_grad():
        for p in broken.parameters():
            p.fill_(float("nan"))
    runner = PolicyRunner(broken, RunnerConfig(), proprio)
    _feed(runner, 0.0, 1.0)
    with pytest.raises(PolicyOutputError):
        runner.plan(S)


def test_point_clouds_are_resampled_and_must_be_in_the_base_frame(proprio) -> None:  # type: ignore[no-untyped-def]
    from mof_core.policy.config import PointCloudConfig

    policy = _policy(pointcloud=PointCloudConfig(enabled=True, camera="head", n_points=32, feature_dim=16,
                                                 hidden=(16, 16)))
    runner = PolicyRunner(policy, RunnerConfig(), proprio)
    assert runner.point_clouds == ("head",)
    cloud = np.random.default_rng(1).normal(size=(10, 3)).astype(np.float32)
    with pytest.raises(ObservationError, match="frame 'head_camera'"):
        runner.add_points("head", S, cloud, frame_id="head_camera")
    _feed(runner, 0.0, 1.0)
    for t in (0.8, 0.9, 1.0):
        runner.add_points("head", round(t * S), cloud)
    window, _ = runner.window(S)
    points = window.streams["points/head"]
    assert points.shape == (2, 32, 3)
    assert all(any(np.allclose(p, c) for c in cloud) for p in points.reshape(-1, 3))
    chunk = runner.plan(S)
    assert np.all(np.isfinite(chunk.actions))
