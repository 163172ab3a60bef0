"""The router modulation amplitude and its correlation with MoF-MoE's advantage (paper, App.
"Router Modulation Amplitude vs. MoF-MoE Advantage over Oracle Frame").

Per task, from its episodes' late-phase router weights w̄ at task progress p
(`mof_core.analysis.router_plot.RouterEpisode`): every window of every episode falls into one of
B = 10 progress bins, b = min(⌊B p⌋, B − 1); the binned mean of expert e is the mean of w̄_e over
all windows in bin b (the windows of all the task's episodes pooled, as the bold mean line of
Fig. 4 pools them), and

    amplitude = (1/E) Σ_e std_b( mean_{windows in b} w̄_e ),

the standard deviation (population, ddof = 0) over the bins that hold a window. A router that
hands over from one expert to another within the episode has a large amplitude; a constant one
(also a constant but non-uniform one) has 0.

Across tasks, `spearman_amplitude_vs_advantage` gives Spearman's ρ (`scipy.stats.spearmanr`) of
the amplitude against MoF-MoE's advantage over the oracle frame (MoF-MoE's success rate minus
the best single-frame DP's, per task); the paper reports ρ = +0.75 (p = 0.020, n = 9).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mof_core.analysis.router_plot import RouterEpisode

#: the paper's number of within-episode progress bins.
N_PROGRESS_BINS = 10


@dataclass(frozen=True)
class BinnedRouterWeights:
    """``mean`` (B, E): each expert's mean late-phase weight per progress bin (NaN where a bin holds
    no window); ``counts`` (B,): the windows in each bin."""

    mean: np.ndarray
    counts: np.ndarray


def binned_router_weights(episodes: Sequence[RouterEpisode], n_bins: int = N_PROGRESS_BINS) -> BinnedRouterWeights:
    """The pooled per-bin means of the module docstring."""
    if not episodes:
        raise ValueError("no episodes with router weights")
    if not isinstance(n_bins, int) or isinstance(n_bins, bool) or n_bins < 2:
        raise ValueError(f"n_bins must be an integer >= 2, got {n_bins!r}")
    n_experts = episodes[0].weights.shape[1]
    sums = np.zeros((n_bins, n_experts))
    counts = np.zeros(n_bins, dtype=np.int64)
    for i, ep in enumerate(episodes):
        if ep.weights.shape[1] != n_experts:
            raise ValueError(f"episode {i} has {ep.weights.shape[1]} experts, episode 0 has {n_experts}")
        bins = np.minimum(np.floor(ep.progress() * n_bins).astype(np.int64), n_bins - 1)
        np.add.at(sums, bins, ep.weights)
        np.add.at(counts, bins, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], np.nan)
    return BinnedRouterWeights(mean, counts)


def modulation_amplitude(episodes: Sequence[RouterEpisode], n_bins: int = N_PROGRESS_BINS) -> float:
    """The router modulation amplitude of one task's episodes (module docstring)."""
    binned = binned_router_weights(episodes, n_bins)
    filled = binned.mean[binned.counts > 0]
    if filled.shape[0] < 2:
        raise ValueError(f"the episodes' windows fill {filled.shape[0]} of {n_bins} progress bins: "
                         "a modulation over progress needs at least 2")
    return float(filled.std(axis=0, ddof=0).mean())


@dataclass(frozen=True)
class SpearmanResult:
    """Spearman's ρ of the amplitude vs the advantage over ``tasks`` (n of them), its two-sided p
    (exact up to `EXACT_P_MAX_TASKS` tasks)."""

    rho: float
    p_value: float
    n: int
    tasks: tuple[str, ...]


def spearman_amplitude_vs_advantage(
    amplitude: Mapping[str, float], advantage: Mapping[str, float]
) -> SpearmanResult:
    """ρ over the tasks both mappings name (task → amplitude, task → MoF-MoE minus oracle frame)."""
    from scipy.stats import spearmanr

    tasks = tuple(t for t in amplitude if t in advantage)
    if len(tasks) < 3:
        raise ValueError(f"a rank correlation needs at least 3 tasks with both an amplitude and an advantage, "
                         f"got {list(tasks)}")
    x = np.asarray([amplitude[t] for t in tasks], dtype=np.float64)
    y = np.asarray([advantage[t] for t in tasks], dtype=np.float64)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("amplitudes and advantages must be finite")
    for name, v in (("amplitude", x), ("advantage", y)):
        if np.all(v == v[0]):
            raise ValueError(f"every task has the same {name} ({v[0]}): the rank correlation is undefined")
    res = spearmanr(x, y)
    rho = float(res.statistic)
    p_value = exact_spearman_p(x, y, rho) if len(tasks) <= EXACT_P_MAX_TASKS else float(res.pvalue)
    return SpearmanResult(rho, p_value, len(tasks), tasks)


#: up to this many tasks ρ's p-value is exact (all n! pairings; 9! = 362 880), beyond it scipy's
#: t approximation, which for a handful of tasks is far too small (n = 3, ρ = ±1: 0 against 1/3).
EXACT_P_MAX_TASKS = 9


def exact_spearman_p(x: np.ndarray, y: np.ndarray, rho: float) -> float:
    """Two-sided permutation p of Spearman's ρ: the fraction of the n! pairings of the two rank
    vectors whose |ρ| is at least the observed |ρ| (ties keep their average ranks)."""
    from itertools import permutations

    from scipy.stats import rankdata

    rx, ry = rankdata(x), rankdata(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    orders = np.asarray(list(permutations(range(len(ry)))), dtype=np.int64)
    rhos = (ry[orders] @ rx) / np.sqrt((rx @ rx) * (ry @ ry))
    return float(np.mean(np.abs(rhos) >= abs(rho) - 1e-12))


def plot_amplitude_vs_advantage(
    amplitude: Mapping[str, float], advantage: Mapping[str, float], path: str | os.PathLike[str],
    title: str = "Router modulation vs MoF-MoE advantage",
) -> str:
    """Scatter PNG (one labelled point per task, the paper's App. figure) with ρ in the title
    when at least 3 tasks allow it; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in amplitude if t in advantage]
    if not tasks:
        raise ValueError("no task has both an amplitude and an advantage")
    try:
        rho = spearman_amplitude_vs_advantage(amplitude, advantage)
        note = f"Spearman ρ = {rho.rho:+.2f}, p = {rho.p_value:.3f}, n = {rho.n}"
    except ValueError as exc:  # fewer than 3 tasks, or a constant axis: the points, no ρ
        note = f"no ρ: {exc}"
    fig, ax = plt.subplots(figsize=(5.6, 4.0), dpi=120)
    try:
        xs = [amplitude[t] for t in tasks]
        ys = [advantage[t] for t in tasks]
        ax.scatter(xs, ys, color="#37c", zorder=3)
        for t, x, y in zip(tasks, xs, ys):
            ax.annotate(t, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
        ax.axhline(0.0, color="0.5", linewidth=0.8, linestyle=":")
        ax.set_xlabel("router modulation amplitude")
        ax.set_ylabel("MoF-MoE − oracle frame (success)")
        ax.set_title(f"{title}\n{note}", fontsize=9)
        fig.tight_layout()
        fig.savefig(os.fspath(path))
    finally:
        plt.close(fig)
    return os.fspath(path)
