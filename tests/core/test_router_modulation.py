"""mof_core.analysis.router_modulation / router_report: the late phase, the pooled progress bins,
the modulation amplitude on hand-computed cases, Spearman's ρ, the report's files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import permutation_test, rankdata, spearmanr

from mof_core.analysis.router_modulation import (
    binned_router_weights,
    modulation_amplitude,
    plot_amplitude_vs_advantage,
    spearman_amplitude_vs_advantage,
)
from mof_core.analysis.router_plot import RouterEpisode, late_phase_weights
from mof_core.analysis.router_report import router_report

NAMES = ("base_rel", "left", "right", "rel_traj")


def _per_step(late: np.ndarray, steps: int = 16, early: np.ndarray | None = None) -> np.ndarray:
    """(N, steps, E): the first steps − 4 rows `early` (default: uniform), the last 4 rows `late`."""
    n, e = late.shape
    early = np.full((n, e), 1.0 / e) if early is None else early
    return np.concatenate([np.repeat(early[:, None], steps - 4, axis=1), np.repeat(late[:, None], 4, axis=1)], axis=1)


def test_late_phase_is_the_mean_of_the_last_four_denoising_steps() -> None:
    rng = np.random.default_rng(0)
    w = rng.dirichlet(np.ones(4), size=(3, 16))  # (windows, steps, experts)
    np.testing.assert_allclose(late_phase_weights(w), w[:, 12:].mean(axis=1), atol=1e-15)
    np.testing.assert_allclose(late_phase_weights(w).sum(-1), 1.0)
    np.testing.assert_allclose(late_phase_weights(w[:, :2]), w[:, :2].mean(axis=1))  # fewer steps than 4: all
    # the early steps do not enter
    late = np.array([[0.7, 0.1, 0.1, 0.1]])
    np.testing.assert_allclose(late_phase_weights(_per_step(late, early=np.array([[0.0, 0.0, 0.0, 1.0]]))), late)
    with pytest.raises(ValueError, match="late_steps"):
        late_phase_weights(w, 0)
    with pytest.raises(ValueError, match="denoising steps"):
        late_phase_weights(np.ones(4))


def test_constant_weights_have_zero_amplitude_even_when_not_uniform() -> None:
    w = np.array([0.6, 0.2, 0.15, 0.05])
    eps = [RouterEpisode.from_progress(np.linspace(0, 1, n), _per_step(np.tile(w, (n, 1)))) for n in (7, 23, 40)]
    assert modulation_amplitude(eps) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(binned_router_weights(eps).mean, np.tile(w, (10, 1)), atol=1e-12)


def test_a_hand_computed_handoff() -> None:
    # Two experts. Windows at progress (k + 0.5)/10, one per bin: expert 0 holds 0.8 over the first
    # half and 0.2 over the second, expert 1 the rest. Binned means {0.8 ×5, 0.2 ×5}: std 0.3
    # for each expert, amplitude 0.3. A ramp 0, 1/9, …, 1 over the bins: std = (1/9)·√(99/12).
    p = (np.arange(10) + 0.5) / 10
    w0 = np.where(p < 0.5, 0.8, 0.2)
    step = RouterEpisode.from_progress(p, _per_step(np.stack([w0, 1 - w0], axis=1)))
    assert modulation_amplitude([step]) == pytest.approx(0.3, abs=1e-12)
    ramp = np.arange(10) / 9
    ramp_ep = RouterEpisode.from_progress(p, _per_step(np.stack([ramp, 1 - ramp], axis=1)))
    assert modulation_amplitude([ramp_ep]) == pytest.approx(np.sqrt(99 / 12) / 9, abs=1e-12)
    # three experts, only one of which moves: 0.3 (expert 0), 0.3 (expert 1 mirrors it), 0 → 0.2
    three = np.stack([0.8 * w0, 0.8 * (1 - w0), np.full(10, 0.2)], axis=1)
    ep3 = RouterEpisode.from_progress(p, _per_step(three))
    assert modulation_amplitude([ep3]) == pytest.approx((0.8 * 0.3 * 2 + 0.0) / 3, abs=1e-12)


def test_bins_pool_the_windows_of_all_episodes_and_progress_one_is_in_the_last_bin() -> None:
    # Episode A hands expert 0 → 1, episode B the other way: each alone has amplitude 0.4, pooled
    # per bin they cancel to 0.5 / 0.5 everywhere: the task's amplitude is 0 (the bold mean line
    # of Fig. 4 is flat).
    p = np.linspace(0, 1, 20)
    a = np.where(p < 0.5, 0.9, 0.1)
    ep_a = RouterEpisode.from_progress(p, _per_step(np.stack([a, 1 - a], axis=1)))
    ep_b = RouterEpisode.from_progress(p, _per_step(np.stack([1 - a, a], axis=1)))
    assert modulation_amplitude([ep_a]) == pytest.approx(0.4, abs=1e-12)
    assert modulation_amplitude([ep_a, ep_b]) == pytest.approx(0.0, abs=1e-12)
    binned = binned_router_weights([ep_a])
    assert binned.counts.tolist() == [2] * 10 and binned.counts.sum() == 20  # p = 1.0 counted in bin 9
    # windows weigh equally: a bin with 3 windows of one episode and 1 of another averages all 4
    e1 = RouterEpisode.from_progress([0.05, 0.06, 0.07, 0.95], _per_step(np.array([[1.0, 0], [1.0, 0], [1.0, 0], [0.5, 0.5]])))
    e2 = RouterEpisode.from_progress([0.01, 0.99], _per_step(np.array([[0.0, 1.0], [0.5, 0.5]])))
    m = binned_router_weights([e1, e2])
    np.testing.assert_allclose(m.mean[0], [0.75, 0.25])
    assert np.isnan(m.mean[1:9]).all() and m.counts.tolist() == [4, 0, 0, 0, 0, 0, 0, 0, 0, 2]
    # the std runs over the filled bins only: 0.75 and 0.5 → 0.125 for both experts
    assert modulation_amplitude([e1, e2]) == pytest.approx(0.125, abs=1e-12)
    with pytest.raises(ValueError, match="at least 2"):
        modulation_amplitude([RouterEpisode.from_progress([0.1, 0.12], _per_step(np.array([[1.0, 0], [0, 1.0]])))])


def test_rollout_progress_is_the_chunk_stamp_over_the_episode_duration() -> None:
    from sim_bridge.closed_loop import EpisodeResult

    rng = np.random.default_rng(3)
    per_chunk = [rng.dirichlet(np.ones(4), size=16) for _ in range(5)]  # 5 planned chunks
    # the fifth was planned but the episode ended before it was handed over: no stamp
    result = EpisodeResult(seed=0, success=True, duration_s=8.0, guard_latched=False, guard_latch_time_s=None,
                           guard_reason="", first_over_limit_s=None, peak_wrist_force_n=0.0, peak_wrist_torque_nm=0.0,
                           base_travel_m=0.0, base_displacement_m=0.0, chunks=4, chunks_refused=0, plans_refused=0,
                           refusals=[], mean_latency_s=0.0, wall_s=1.0, cpu_s=1.0,
                           chunk_times=[(0.0, 0.05), (1.6, 1.65), (3.2, 3.25), (4.8, 4.85)], router_weights=per_chunk,
                           expert_names=NAMES)
    ep = RouterEpisode.from_rollout(result)
    np.testing.assert_allclose(ep.progress(), [0.0, 0.2, 0.4, 0.6])
    np.testing.assert_allclose(ep.weights, np.stack([w[12:].mean(axis=0) for w in per_chunk[:4]]), atol=1e-15)
    # the JSON summary (`mof rollout --json`) carries the same episode, to its rounding
    summary = json.loads(json.dumps(result.to_dict()))
    assert summary["chunk_stamps_s"] == [0.0, 1.6, 3.2, 4.8] and len(summary["router_late_weights_per_chunk"]) == 4
    from_json = RouterEpisode.from_summary(summary)
    np.testing.assert_array_equal(from_json.stamps_ns, ep.stamps_ns)
    assert from_json.span_ns == ep.span_ns
    np.testing.assert_allclose(from_json.weights, ep.weights, atol=5e-7)
    with pytest.raises(ValueError, match="router_late_weights_per_chunk"):
        RouterEpisode.from_summary({k: v for k, v in summary.items() if k != "router_late_weights_per_chunk"})
    with pytest.raises(ValueError, match="no chunk with router weights"):
        RouterEpisode.from_rollout(EpisodeResult(**{**result.__dict__, "router_weights": []}))
    with pytest.raises(ValueError, match="outside the episode's span"):
        RouterEpisode.from_rollout(EpisodeResult(**{**result.__dict__, "duration_s": 4.0}))
    with pytest.raises(ValueError, match="progress must be"):
        RouterEpisode.from_progress([0.5, 1.2], _per_step(np.full((2, 4), 0.25)))
    with pytest.raises(ValueError, match="per_step must be"):
        RouterEpisode.from_progress([0.5], np.full((2, 16, 4), 0.25))


def test_spearman_is_the_rank_correlation() -> None:
    amp = {"a": 0.01, "b": 0.05, "c": 0.02, "d": 0.09}
    up = {t: 3 * v - 0.1 for t, v in amp.items()}  # monotone increasing (not linear in ranks)
    r = spearman_amplitude_vs_advantage(amp, {t: v**3 for t, v in up.items()})
    assert r.rho == pytest.approx(1.0) and r.n == 4 and r.tasks == ("a", "b", "c", "d")
    assert spearman_amplitude_vs_advantage(amp, {t: -v for t, v in amp.items()}).rho == pytest.approx(-1.0)
    # one swapped pair of four: ρ = 1 − 6 Σd² / (n(n² − 1)) = 1 − 6·2/60 = 0.8
    adv = {"a": 1.0, "c": 3.0, "b": 2.0, "d": 4.0}  # ranks a1 c3 b2 d4 vs amplitude ranks a1 c2 b3 d4
    r = spearman_amplitude_vs_advantage(amp, adv)
    assert r.rho == pytest.approx(0.8)
    x, y = rankdata([amp[t] for t in r.tasks]), rankdata([adv[t] for t in r.tasks])
    assert r.rho == pytest.approx(np.corrcoef(x, y)[0, 1])
    # only the tasks both name count
    assert spearman_amplitude_vs_advantage({**amp, "e": 0.5}, adv).n == 4
    with pytest.raises(ValueError, match="at least 3 tasks"):
        spearman_amplitude_vs_advantage({"a": 0.1, "b": 0.2}, {"a": 1.0, "b": 2.0})
    with pytest.raises(ValueError, match="same advantage"):
        spearman_amplitude_vs_advantage(amp, dict.fromkeys(amp, 0.1))


def test_spearmans_p_is_exact_for_a_handful_of_tasks() -> None:
    """Three tasks in perfect order: 2 of the 3! pairings reach |ρ| = 1, so p = 1/3, where the t
    approximation gives 0; four in order, 2 of 24; the paper's n = 9 is still exact, beyond it the
    t approximation."""
    three = spearman_amplitude_vs_advantage({"a": 0.1, "b": 0.2, "c": 0.3}, {"a": 3.0, "b": 2.0, "c": 1.0})
    assert three.rho == pytest.approx(-1.0) and three.p_value == pytest.approx(1 / 3)
    four = spearman_amplitude_vs_advantage(dict(zip("abcd", (1, 2, 3, 4))), dict(zip("abcd", (1, 2, 3, 4))))
    assert four.p_value == pytest.approx(2 / 24)
    rng = np.random.default_rng(3)
    x, y = rng.random(6), rng.random(6)
    r = spearman_amplitude_vs_advantage(dict(zip("abcdef", x)), dict(zip("abcdef", y)))
    ref = permutation_test((x,), lambda a: spearmanr(a, y).statistic, permutation_type="pairings",
                           n_resamples=np.inf, alternative="two-sided")
    assert r.p_value == pytest.approx(float(ref.pvalue), abs=1e-9)
    many = {str(i): float(v) for i, v in enumerate(rng.random(12))}
    adv = {k: v + 0.3 * rng.random() for k, v in many.items()}
    assert spearman_amplitude_vs_advantage(many, adv).p_value == pytest.approx(
        spearmanr(list(many.values()), list(adv.values())).pvalue)


def test_report_writes_the_plots_and_the_numbers(tmp_path) -> None:
    p = np.linspace(0, 1, 30)
    handoff = np.where(p < 0.5, 0.7, 0.1)
    w_moving = np.stack([handoff, 0.8 - handoff, np.full(30, 0.1), np.full(30, 0.1)], axis=1)
    episodes = {
        "moving": [RouterEpisode.from_progress(p, _per_step(w_moving)) for _ in range(3)],
        "still": [RouterEpisode.from_progress(p, _per_step(np.full((30, 4), 0.25)))],
        "mild": [RouterEpisode.from_progress(p, _per_step(0.5 * w_moving + 0.125))],
    }
    report = router_report(episodes, NAMES, tmp_path / "router", advantage={"moving": 0.08, "still": -0.02, "mild": 0.01})
    json.dumps(report)  # JSON-friendly
    assert report["tasks"]["still"]["amplitude"] == pytest.approx(0.0, abs=1e-12)
    assert report["tasks"]["moving"]["amplitude"] == pytest.approx(0.3 * 2 / 4, abs=1e-12)
    assert report["tasks"]["mild"]["amplitude"] == pytest.approx(0.15 * 2 / 4, abs=1e-12)
    assert report["tasks"]["moving"]["episodes"] == 3 and report["tasks"]["moving"]["windows"] == 90
    assert report["spearman"]["rho"] == pytest.approx(1.0) and report["spearman"]["n"] == 3
    for path in [t["plot"] for t in report["tasks"].values()] + [report["modulation_plot"]]:
        with open(path, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    two = router_report({k: episodes[k] for k in ("moving", "still")}, NAMES, tmp_path / "two",
                        advantage={"moving": 0.08, "still": -0.02})
    assert "at least 3 tasks" in two["spearman"]["error"]
    with pytest.raises(ValueError, match="no task has both"):
        plot_amplitude_vs_advantage({"a": 0.1}, {"b": 0.2}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="no episodes"):
        router_report({"empty": []}, NAMES, tmp_path / "e")
