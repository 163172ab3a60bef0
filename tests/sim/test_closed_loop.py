"""sim_bridge.closed_loop: SimEnv + WholeBodyController (the sim's parameter files) + a chunk
policy in lockstep on sim time. Everything is counted in sim time; nothing is timed."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mof_core.action_space import ActionLayout
from sim_bridge.closed_loop import (
    ClosedLoop,
    ClosedLoopConfig,
    LearnedPolicy,
    sim_controller_config,
    transform_actions,
)
from sim_bridge.scripted_policy import ScriptedPolicy, encode_action

SEED = 1_000_003
CYCLE = 0.01


def test_scripted_lift_tray_succeeds_through_the_controller_and_is_recorded(make_env) -> None:
    env = make_env("lift_tray")
    loop = ClosedLoop("lift_tray", ScriptedPolicy("lift_tray"), ClosedLoopConfig(zero_latency=True, record=True), env=env)
    result = loop.run_episode(SEED)
    assert result.success and not result.guard_latched, result.to_dict()
    assert result.first_over_limit_s is None and result.peak_wrist_force_n < 60.0
    # Ended early, on success, like `mof sim`; one chunk every 1.6 s of sim time, handed over at
    # its stamp (no latency), none refused.
    assert result.duration_s < loop.episode_time
    stamps = np.array([s for s, _ in result.chunk_times])
    np.testing.assert_allclose(np.diff(stamps), 1.6, atol=1e-6)
    assert result.chunks == len(stamps) == int(np.ceil(result.duration_s / 1.6 - 1e-9)) and result.chunks_refused == 0
    assert all(abs(h - s) < 1e-9 for s, h in result.chunk_times)
    arrays = result.arrays()
    n = arrays["action"].shape[0]
    assert n == round(result.duration_s / 0.2) or n == round(result.duration_s / 0.2) + 1
    for key in ("ee_left", "ee_right", "gripper", "base_pose", "joint_pos", "objects/tray", "wrench"):
        assert arrays[key].shape[0] == n, key
    # The recorded action is the target for its step, in the odometry frame: the tool centre
    # (world = base_pose · ee) follows it to within the low-pass filter's lag, a few cm (the
    # frame itself is checked on the driving serving task in test_demos_cli).
    layout = ActionLayout.bimanual()
    lag = 2  # steps (0.4 s: the 1 Hz filter's time constant is 0.16 s)
    for side, key in (("left", "ee_left"), ("right", "ee_right")):
        target = arrays["action"][:-lag, layout.arm(side).position]
        reached = np.einsum("tij,tjk->tik", arrays["base_pose"][lag:], arrays[key][lag:])[:, :3, 3]
        assert float(np.median(np.linalg.norm(target - reached, axis=1))) < 0.03, side
    # Grippers: open at the start, closed on the handles at the end (channels 18, 19).
    assert np.all(arrays["action"][0, 18:] == 0.0) and np.all(arrays["action"][-1, 18:] == 1.0)


def test_inference_latency_delays_the_hand_over_in_sim_time(make_env) -> None:
    env = make_env("lift_tray")
    config = ClosedLoopConfig(fixed_latency_s=0.25, episode_time=3.5)
    result = ClosedLoop("lift_tray", ScriptedPolicy("lift_tray"), config, env=env).run_episode(SEED)
    assert [round(s, 6) for s, _ in result.chunk_times] == [0.0, 1.6, 3.2]
    # Handed over at the first control cycle at or after stamp + latency.
    for stamp, handed in result.chunk_times:
        assert handed - stamp == pytest.approx(0.25, abs=CYCLE + 1e-9)
    assert result.duration_s == pytest.approx(3.5, abs=CYCLE)


class PressIntoTable:
    """Drives the right hand straight down at 0.5 m/s (into the tray and table below it)."""

    def __init__(self) -> None:
        self.layout = ActionLayout.bimanual()
        self._start: tuple[float, np.ndarray, np.ndarray] | None = None

    def reset(self) -> None:
        self._start = None

    def plan(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        base, t = obs["base_pose"], float(obs["time"])
        if self._start is None:
            self._start = (t, base @ obs["ee_left"], base @ obs["ee_right"])
        t0, left, right = self._start
        base_inv = np.linalg.inv(base)
        rows = []
        for i in range(16):
            target = right.copy()
            target[2, 3] -= min(0.6, 0.5 * (t + 0.2 * i - t0))
            rows.append(encode_action(self.layout, base_inv @ left, base_inv @ target, (0.0, 0.0)))
        return np.array(rows)


def test_the_guard_latches_in_the_cycle_of_the_first_over_limit_wrench(make_env) -> None:
    env = make_env("lift_tray")
    guard = sim_controller_config().guard
    assert (guard.force_limit_n, guard.torque_limit_nm) == (120.0, 12.0)  # the real robot's limits
    result = ClosedLoop("lift_tray", PressIntoTable(), ClosedLoopConfig(zero_latency=True, episode_time=2.0), env=env).run_episode(SEED)
    assert result.guard_latched and result.first_over_limit_s is not None and result.guard_latch_time_s is not None
    assert 0.0 <= result.guard_latch_time_s - result.first_over_limit_s <= CYCLE + 1e-9
    assert "right wrist" in result.guard_reason and not result.success
    # what the right hand touched when it first went over: a right finger on the tray's right
    # handle, which it drives down into the table (the left hand, under its limits, is not named)
    contacts = result.first_over_limit_contacts
    assert contacts and all(c.startswith("right: ee_finger_r") for c in contacts), contacts
    assert "– tray_handle_right" in contacts[0] and result.to_dict()["first_over_limit_contacts"] == contacts
    # Latched: no chunk was planned after it (the loop stops asking; the controller holds).
    assert all(s <= result.guard_latch_time_s for s, _ in result.chunk_times)


def test_transport_delays_reach_the_guard_and_the_motion_late(make_env) -> None:
    """The controller sees each wrench state_delay_s after the simulator measured it, so the guard
    latches that much after the first over-limit contact; the readings and the commands arrive
    late, so the press hits later than in lockstep."""
    env = make_env("lift_tray")
    lockstep = ClosedLoop("lift_tray", PressIntoTable(), ClosedLoopConfig(zero_latency=True, episode_time=2.0),
                          env=env).run_episode(SEED)  # fmt: skip
    delayed = ClosedLoop("lift_tray", PressIntoTable(),
                         ClosedLoopConfig(zero_latency=True, episode_time=2.0, state_delay_s=0.05, command_delay_s=0.03),
                         env=env).run_episode(SEED)  # fmt: skip
    assert lockstep.guard_latched and delayed.guard_latched
    assert lockstep.first_over_limit_s is not None and delayed.first_over_limit_s is not None
    assert delayed.guard_latch_time_s is not None and lockstep.guard_latch_time_s is not None
    assert lockstep.guard_latch_time_s - lockstep.first_over_limit_s <= CYCLE + 1e-9
    assert delayed.guard_latch_time_s - delayed.first_over_limit_s == pytest.approx(0.05, abs=CYCLE + 1e-9)
    # the first reading arrives 0.05 s late and the first command 0.03 s after that: contact comes
    # later (not 0.08 s later: the target runs on the clock and the controller catches up)
    assert delayed.first_over_limit_s > lockstep.first_over_limit_s + CYCLE


def _tiny_policy():  # type: ignore[no-untyped-def]
    from mof_core.normalizer import FrameNormalizer
    from mof_core.policy import build_policy, preset

    torch.manual_seed(0)
    config = preset("tiny")
    policy = build_policy(config)
    rng = np.random.default_rng(0)
    layout = config.action_layout
    normalizer = FrameNormalizer.fit(layout, {f: rng.uniform(-0.5, 0.5, (64, layout.dim)) for f in config.frames_needed})
    policy.set_normalizer(normalizer)
    return policy.eval()


def test_a_learned_policy_runs_through_the_policy_runner(make_env) -> None:
    torch.set_num_threads(1)
    env = make_env("lift_tray")
    policy = LearnedPolicy(_tiny_policy())
    config = ClosedLoopConfig(zero_latency=True, episode_time=3.3)
    result = ClosedLoop("lift_tray", policy, config, env=env).run_episode(SEED)
    # The runner's window is stamped with the newest observation: the chunk's stamp is its
    # planning time on the 100 Hz state grid, every 1.6 s.
    assert [round(s, 6) for s, _ in result.chunk_times] == [0.0, 1.6, 3.2]
    assert len(result.router_weights) == 3 and result.expert_names
    for weights in result.router_weights:
        assert weights.shape[1] == len(result.expert_names)
        np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-4)
    summary = result.to_dict()
    assert len(summary["router_weights_per_chunk"]) == 3


def test_transform_actions_moves_poses_and_keeps_grippers() -> None:
    layout = ActionLayout.bimanual()
    rng = np.random.default_rng(0)
    poses = []
    for _ in range(2):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        pose = np.eye(4)
        pose[:3, :3] = q * np.sign(np.linalg.det(q))
        pose[:3, 3] = rng.normal(size=3)
        poses.append(pose)
    action = encode_action(layout, poses[0], poses[1], (0.3, 0.7))
    transform = np.eye(4)
    transform[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    transform[:3, 3] = (1.0, 2.0, 0.5)
    moved = transform_actions(action[None], transform)[0]
    np.testing.assert_allclose(moved, encode_action(layout, transform @ poses[0], transform @ poses[1], (0.3, 0.7)), atol=1e-12)
    np.testing.assert_allclose(transform_actions(moved, np.linalg.inv(transform)), action, atol=1e-12)


class Recorded:
    """A policy whose planned chunks are kept (the hooks are passed through)."""

    def __init__(self, inner: LearnedPolicy) -> None:
        self.inner = inner
        self.channel_names = inner.channel_names
        self.chunks: list[np.ndarray] = []

    def reset(self) -> None:
        self.inner.reset()
        self.chunks = []

    def seed(self, seed: int) -> None:
        self.inner.seed(seed)

    def observe(self, env) -> None:  # type: ignore[no-untyped-def]
        self.inner.observe(env)

    def observation_reach(self) -> float | None:
        return self.inner.observation_reach()

    def plan(self, obs):  # type: ignore[no-untyped-def]
        actions, info = self.inner.plan(obs)
        self.chunks.append(np.array(actions))
        return actions, info


def test_a_learned_episode_is_a_function_of_its_seed(make_env) -> None:
    """The sampling noise is seeded per episode: the same seed gives the same chunks whatever ran
    before it in the worker, another seed other ones."""
    torch.set_num_threads(1)
    env = make_env("lift_tray")
    policy = Recorded(LearnedPolicy(_tiny_policy()))
    loop = ClosedLoop("lift_tray", policy, ClosedLoopConfig(zero_latency=True, episode_time=1.7), env=env)

    def chunks(seed: int) -> np.ndarray:
        loop.run_episode(seed)
        return np.stack(policy.chunks)

    first = chunks(SEED)
    chunks(SEED + 1)
    torch.randn(100)  # someone else drew from the global generator in between
    again, other = chunks(SEED), chunks(SEED + 1)
    assert first.shape[0] == 2  # planned at 0 and 1.6 s
    np.testing.assert_array_equal(first, again)
    assert np.abs(first - other).max() > 1e-3


def test_feeding_only_the_cycles_a_window_can_reach_changes_nothing(make_env) -> None:
    """The loop skips feeding the runner the cycles the next plan's window cannot pick from
    (`LearnedPolicy.observation_reach`): the chunks and the whole episode must be those of feeding
    every cycle, as policy_node is fed, while most cycles are skipped."""
    torch.set_num_threads(1)
    env = make_env("lift_tray")
    policy = Recorded(LearnedPolicy(_tiny_policy()))
    inner = policy.inner
    fed: list[float] = []
    observe = inner.observe

    def counted(env_):  # type: ignore[no-untyped-def]
        fed.append(env_.time)
        observe(env_)

    inner.observe = counted  # type: ignore[method-assign]
    config = ClosedLoopConfig(fixed_latency_s=0.25, episode_time=3.4)
    loop = ClosedLoop("lift_tray", policy, config, env=env)
    reach = inner.observation_reach()
    assert reach is not None and reach == pytest.approx(0.3)  # (2 − 1)·0.2 s + the 0.1 s tolerance
    results = {}
    for mode in ("reach", "every cycle"):
        if mode == "every cycle":
            inner.observation_reach = lambda: None  # type: ignore[method-assign]
        fed.clear()
        result = loop.run_episode(SEED)
        results[mode] = (np.stack(policy.chunks), env.data.qpos.copy(), len(fed), result.to_dict())
    (chunks_r, qpos_r, n_r, res_r), (chunks_e, qpos_e, n_e, res_e) = results["reach"], results["every cycle"]
    assert chunks_r.shape[0] == 3  # planned at 0, 1.6 and 3.2 s
    np.testing.assert_array_equal(chunks_r, chunks_e)
    np.testing.assert_array_equal(qpos_r, qpos_e)
    assert res_r["router_weights_per_chunk"] == res_e["router_weights_per_chunk"]
    assert n_e == 340 and n_r < 0.45 * n_e  # fed: everything up to the first plan, then ~0.31 s per 1.6 s


@pytest.mark.parametrize("bad", [{"replan_period": 0.0}, {"action_dt": -0.2}, {"episode_time": float("nan")},
                                 {"fixed_latency_s": -0.1}, {"state_delay_s": -0.01},
                                 {"command_delay_s": float("inf")}])  # fmt: skip
def test_config_refuses_bad_timing(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        ClosedLoopConfig(**bad)  # type: ignore[arg-type]


class RefusesTwice:
    """Refuses its first two plans (as a runner refuses stale observations), then plans."""

    def __init__(self) -> None:
        self.inner = ScriptedPolicy("lift_tray")
        self.calls = 0

    def reset(self) -> None:
        self.inner.reset()
        self.calls = 0

    def plan(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self.calls += 1
        if self.calls <= 2:
            raise ValueError("observations are stale")
        return self.inner.plan(obs)


def test_a_refused_plan_is_retried_after_the_nodes_check_period(make_env) -> None:
    env = make_env("lift_tray")
    config = ClosedLoopConfig(zero_latency=True, episode_time=0.5)
    result = ClosedLoop("lift_tray", RefusesTwice(), config, env=env).run_episode(SEED)
    assert result.plans_refused == 2 and all("stale" in r for r in result.refusals)
    assert [round(s, 6) for s, _ in result.chunk_times] == [0.1]  # two retries 0.05 s apart


class PlansNaNTwice(RefusesTwice):
    """Its first two plans hold a NaN (actions that make no valid ActionChunkData)."""

    def plan(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self.calls += 1
        actions = np.array(self.inner.plan(obs), dtype=float)
        if self.calls <= 2:
            actions[3, 5] = np.nan
        return actions


def test_actions_that_make_no_chunk_are_a_refused_plan_as_in_policy_node(make_env) -> None:
    """policy_node publishes nothing when the chunk cannot be built: the controller never sees it."""
    env = make_env("lift_tray")
    config = ClosedLoopConfig(zero_latency=True, episode_time=0.5)
    result = ClosedLoop("lift_tray", PlansNaNTwice(), config, env=env).run_episode(SEED)
    assert result.plans_refused == 2 and result.chunks_refused == 0
    assert all("plan refused: chunk has non-finite actions (first at step 3" in r for r in result.refusals), result.refusals
    assert [round(s, 6) for s, _ in result.chunk_times] == [0.1]
