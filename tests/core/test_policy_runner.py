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
    assert chunk.data.stamp_ns == S
    assert chunk.data.actions.shape == (policy.config.horizon, 20) and np.all(np.isfinite(chunk.data.actions))
    assert chunk.data.channel_names == tuple(policy.layout.channel_names)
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
    assert chunk.data.stamp_ns == round(0.3 * S)


def test_a_chunk_planned_before_a_reset_is_dropped(policy, proprio) -> None:  # type: ignore[no-untyped-def]
    runner = PolicyRunner(policy, RunnerConfig(), proprio)
    _feed(runner, 0.0, 1.0)
    chunk = runner.plan(S)
    runner.reset()
    assert not runner.accept(chunk)
    assert not runner.due(S)  # the history is empty after the reset
    with pytest.raises(ObservationError, match="no 'joint_states' observation"):
        runner.plan(S)


def test_a_chunk_planned_on_the_clock_before_a_rewind_is_dropped(policy, proprio) -> None:  # type: ignore[no-untyped-def]
    """The sim rewinds its clock at a reset before anyone calls `reset`: a chunk whose inference
    straddles the rewind (planned at t=10 s from the old episode) must not be published at t=0.5 s."""
    runner = PolicyRunner(policy, RunnerConfig(replan_period=0.8), proprio)
    _feed(runner, 9.0, 10.0)
    assert runner.due(10 * S)
    straddling = runner.plan(10 * S)  # inference starts on the old clock ...
    assert straddling.data.stamp_ns == 10 * S
    _feed(runner, 0.0, 0.5, base_x=5.0)  # ... the sim resets meanwhile; no /mof/reset yet
    assert not runner.accept(straddling, now_ns=round(0.5 * S))
    # the next chunk comes from the new episode at once, and is accepted on the new clock
    assert runner.due(round(0.5 * S))
    fresh = runner.plan(round(0.5 * S))
    assert fresh.data.stamp_ns == round(0.5 * S)
    assert runner.accept(fresh, now_ns=round(0.55 * S))
    assert not runner.due(round(0.6 * S))  # and replanning is paced from it
    # a chunk stamped ahead of the clock is dropped even when no earlier reading showed the
    # rewind (a runner that never looked at the old clock), and kept within the tolerance
    other = PolicyRunner(policy, RunnerConfig(future_tolerance=0.25), proprio)
    _feed(other, 9.0, 10.0)
    chunk = other.plan(10 * S)
    assert not other.accept(chunk, now_ns=round(0.5 * S))
    assert other.accept(chunk, now_ns=round(9.8 * S))
    # without a clock reading the old behaviour stays: only a reset drops a chunk
    assert other.accept(other.plan(10 * S))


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
    assert np.all(np.isfinite(chunk.data.actions))


def _tray_pose(t: float) -> np.ndarray:
    pose = np.eye(4)
    c, s = np.cos(0.3 * t), np.sin(0.3 * t)
    pose[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = [0.6 + 0.05 * t, -0.1, 0.8]
    return pose


def test_object_poses_are_one_more_aligned_stream(proprio) -> None:  # type: ignore[no-untyped-def]
    policy = _policy(objects=("tray",))
    runner = PolicyRunner(policy, RunnerConfig(max_obs_age=0.5), proprio)
    assert runner.objects == ("tray",) and "objects" in runner.history.stream_names
    _feed(runner, 0.0, 1.0)
    assert not runner.due(S)  # no object poses yet
    with pytest.raises(ObservationError, match="'objects'"):
        runner.plan(S)
    cup = np.eye(4)
    for t in np.arange(0.0, 1.0 + 1e-9, 0.01):  # at the odometry rate, with an object the policy ignores
        runner.add_objects(round(t * S), ["cup", "tray"], np.stack([cup, _tray_pose(t)]))
    window, _ = runner.window(S)
    obs = runner.observation(window)
    assert obs["objects/tray"].shape == (1, 2, 4, 4) and obs["objects/tray"].dtype == np.float32
    for k, stamp in enumerate(window.sample_stamps_ns["objects"]):
        np.testing.assert_allclose(obs["objects/tray"][0, k], _tray_pose(stamp / S), atol=1e-6)
    assert runner.plan(S).data.actions.shape == (policy.config.horizon, 20)
    # the same staleness rule as every stream: objects that stopped 0.6 s ago refuse the window
    _feed(runner, 1.0, 1.6)
    with pytest.raises(ObservationError, match=r"'objects' is 0\.600 s old"):
        runner.plan(round(1.6 * S))
    with pytest.raises(ObservationError, match=r"lack \['tray'\]"):
        runner.add_objects(S, ["cup"], cup[None])
    with pytest.raises(ObservationError, match="frame 'odom'"):
        runner.add_objects(S, ["tray"], cup[None], frame_id="odom")
    sheared = cup.copy()
    sheared[0, 1] = 0.3
    with pytest.raises(ObservationError, match="not finite rigid"):
        runner.add_objects(S, ["tray"], sheared[None])
    blind = PolicyRunner(_policy(), RunnerConfig(), proprio)
    blind.add_objects(S, ["tray"], cup[None])  # a policy without objects ignores them
    assert "objects" not in blind.history.stream_names


def test_the_scripted_demonstrator_runs_through_the_runner_on_the_live_state(proprio) -> None:  # type: ignore[no-untyped-def]
    # Real simulator, real forward kinematics: the runner's observation (FK of the joint states,
    # odometry, object poses) gives the scripted policy the same plan as the simulator's own
    # observation does, and the chunk is marked "scripted" with no router weights.
    from mof_core.planner_policy import PlannerPolicy
    from mof_core.policy_runner import SCRIPTED_MODE
    from sim_bridge.model import SimModelConfig
    from sim_bridge.scripted_policy import ScriptedPolicy
    from sim_bridge.sim_env import SimEnv

    env = SimEnv("lift_tray", SimModelConfig(cameras=()))
    env.reset(seed=3)
    scripted = ScriptedPolicy("lift_tray")
    planner = PlannerPolicy(scripted, scripted.layout, scripted.horizon, scripted.action_dt, env.task.objects)
    runner = PolicyRunner(planner, RunnerConfig(replan_period=1.6), proprio)
    assert runner.n_obs_steps == 1 and runner.objects == env.task.objects
    _feed_sim(runner, env, 0.3)
    now = round(env.time * S)
    assert runner.due(now)
    chunk = runner.plan(now)
    assert chunk.mode == SCRIPTED_MODE and chunk.router_per_step.size == 0 and chunk.expert_names == ()
    assert chunk.data.actions.shape == (16, 20) and chunk.data.stamp_ns == now
    reference = ScriptedPolicy("lift_tray")
    obs = env.observation(images=False)
    np.testing.assert_allclose(chunk.data.actions, reference.plan(obs), atol=1e-4)
    assert runner.accept(chunk, now)
    # a reset restarts the script: the next chunk starts again from where the hands are now (nothing
    # commands the robot, so they are still at home), while the script it replaces has moved on
    runner.reset()
    _feed_sim(runner, env, 1.0)
    now = round(env.time * S)
    restart = runner.plan(now)
    obs = env.observation(images=False)
    np.testing.assert_allclose(_hand_positions(restart.data.actions[0], scripted.layout), _hand_positions_of(obs), atol=1e-4)
    continued = reference.plan(obs)[0]
    assert np.abs(_hand_positions(continued, scripted.layout) - _hand_positions_of(obs)).max() > 1e-2


def _feed_sim(runner: PolicyRunner, env, duration: float) -> None:  # type: ignore[no-untyped-def]
    """Step ``env`` (no command: the robot holds) for ``duration`` s, feeding the runner at 100 Hz."""
    for _ in range(round(duration / 0.01)):
        env.step(duration=0.01)
        stamp = round(env.time * S)
        names, q, _ = env.joint_state()
        runner.add_joint_state(stamp, names, q)
        runner.add_base_pose(stamp, env.base_pose())
        objects = env.object_poses_base()
        runner.add_objects(stamp, list(objects), np.stack(list(objects.values())))


def _hand_positions(action: np.ndarray, layout) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.concatenate([action[layout.arm("left").position], action[layout.arm("right").position]])


def _hand_positions_of(obs: dict) -> np.ndarray:
    return np.concatenate([obs["ee_left"][:3, 3], obs["ee_right"][:3, 3]])


class _ResetDuringPlan:
    """A scripted planner whose next plan is overtaken by a reset: policy_node runs /mof/reset on its
    executor thread while the worker thread plans, so `PolicyRunner.reset` can come between the
    worker's observation window and the planner's call. Armed by setting ``runner``."""

    def __init__(self, inner) -> None:  # type: ignore[no-untyped-def]
        self.inner = inner
        self.runner: PolicyRunner | None = None

    def reset(self) -> None:
        self.inner.reset()

    def plan(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.runner is not None:
            runner, self.runner = self.runner, None
            runner.reset()  # the service, on the other thread, while this plan runs
        return self.inner.plan(obs)


def test_a_reset_during_a_plan_restarts_the_script_from_the_live_state_after_it(proprio) -> None:  # type: ignore[no-untyped-def]
    # The plan that the reset overtakes uses the pre-reset observation; it must neither be
    # published nor start the new episode's script (its chunks would continue a script started
    # before the reset): the first plan after the reset starts from where the hands are then.
    from mof_core.planner_policy import PlannerPolicy
    from sim_bridge.model import SimModelConfig
    from sim_bridge.scripted_policy import ScriptedPolicy
    from sim_bridge.sim_env import SimEnv

    env = SimEnv("lift_tray", SimModelConfig(cameras=()))
    env.reset(seed=3)
    scripted = ScriptedPolicy("lift_tray")
    racing = _ResetDuringPlan(scripted)
    runner = PolicyRunner(PlannerPolicy(racing, scripted.layout, scripted.horizon, scripted.action_dt, env.task.objects),
                          RunnerConfig(replan_period=0.8), proprio)
    _feed_sim(runner, env, 0.3)
    first = runner.plan(round(env.time * S))
    assert runner.accept(first, round(env.time * S))
    _feed_sim(runner, env, 0.8)
    racing.runner = runner
    overtaken = runner.plan(round(env.time * S))
    assert not runner.accept(overtaken, round(env.time * S))
    _feed_sim(runner, env, 1.0)
    now = round(env.time * S)
    assert runner.due(now)
    restart = runner.plan(now)
    assert runner.accept(restart, now)
    hands = _hand_positions_of(env.observation(images=False))
    np.testing.assert_allclose(_hand_positions(restart.data.actions[0], scripted.layout), hands, atol=1e-4)


def test_planner_policy_restarts_the_script_when_the_clock_goes_back() -> None:
    # ScriptedPolicy refuses a time before its episode's first plan; the planner adapter must see
    # a rewound clock (a sim reset) as a new episode and restart the script instead.
    from mof_core.planner_policy import PlannerPolicy
    from sim_bridge.model import SimModelConfig
    from sim_bridge.scripted_policy import ScriptedPolicy
    from sim_bridge.sim_env import SimEnv

    env = SimEnv("lift_tray", SimModelConfig(cameras=()))
    obs = env.reset(seed=2)
    scripted = ScriptedPolicy("lift_tray")
    planner = PlannerPolicy(scripted, scripted.layout, scripted.horizon, scripted.action_dt, env.task.objects)

    def batched(o: dict, time: float) -> dict:
        keys = planner.config.obs_keys
        return {k: np.asarray(time if k == "time" else o[k])[None, None] for k in keys}

    late = planner.predict_action(batched(obs, 5.0)).actions
    with pytest.raises(ValueError, match="before the episode's first plan"):
        scripted.plan({**obs, "time": np.array(1.0)})  # what would happen without the restart
    early = planner.predict_action(batched(obs, 1.0)).actions
    np.testing.assert_allclose(early, late, atol=1e-12)  # the same state: the same first chunk
    with pytest.raises(ValueError, match="missing 'objects/tray'"):
        planner.predict_action({k: v for k, v in batched(obs, 1.2).items() if k != "objects/tray"})
    short = PlannerPolicy(scripted, scripted.layout, 8, scripted.action_dt, env.task.objects)
    with pytest.raises(ValueError, match=r"shape \(16, 20\), expected \(8, 20\)"):
        short.predict_action(batched(obs, 1.4))
