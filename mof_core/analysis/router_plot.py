"""Router weights over task progress: the paper's Fig. 4 / App. "Router Analysis" plot.

For each episode, the late-phase router weights of every chunk (mean over the last 4 denoising
steps, see `mof_ros.messages.late_phase_mean`) are placed at the chunk's task progress

    progress = (t_chunk − t_start) / (t_end − t_start) ∈ [0, 1],

where t_start / t_end are the episode's first and last chunk stamps (an episode with a single
chunk sits at progress 0). Each episode is linearly interpolated onto a common progress grid;
the across-episode mean is the bold line, the episodes the faint lines, and the dotted line marks
the uniform weight 1/n_experts.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RouterEpisode:
    """The router weights of one episode: ``stamps_ns`` (N,), ``weights`` (N, n_experts)."""

    stamps_ns: np.ndarray
    weights: np.ndarray

    def __post_init__(self) -> None:
        stamps = np.asarray(self.stamps_ns, dtype=np.int64)
        weights = np.asarray(self.weights, dtype=np.float64)
        if stamps.ndim != 1 or stamps.size < 1:
            raise ValueError(f"stamps_ns must be a non-empty 1-D array, got shape {stamps.shape}")
        if weights.ndim != 2 or weights.shape[0] != stamps.size:
            raise ValueError(f"weights must be (N={stamps.size}, n_experts), got shape {weights.shape}")
        if not np.all(np.isfinite(weights)):
            raise ValueError("router weights contain non-finite values")
        if np.any(np.abs(weights.sum(axis=1) - 1.0) > 1e-3):
            raise ValueError("every chunk's router weights must sum to 1")
        order = np.argsort(stamps, kind="stable")
        object.__setattr__(self, "stamps_ns", stamps[order])
        object.__setattr__(self, "weights", weights[order])

    def progress(self) -> np.ndarray:
        """Task progress of every chunk in [0, 1]."""
        span = self.stamps_ns[-1] - self.stamps_ns[0]
        if span <= 0:
            return np.zeros(self.stamps_ns.size)
        return (self.stamps_ns - self.stamps_ns[0]) / span


@dataclass(frozen=True)
class RouterTrajectories:
    """Episodes resampled on ``grid`` (G,): ``per_episode`` (E, G, n_experts), ``mean`` (G, n_experts)."""

    grid: np.ndarray
    per_episode: np.ndarray
    mean: np.ndarray
    expert_names: tuple[str, ...]


def router_trajectories(
    episodes: Sequence[RouterEpisode], expert_names: Sequence[str], grid_points: int = 101
) -> RouterTrajectories:
    """Resample every episode's weights on a common progress grid and average across episodes.

    Interpolation is linear in progress and keeps each row summing to 1 (a convex combination of
    rows that do). An episode with one chunk is constant.
    """
    if not episodes:
        raise ValueError("no episodes with router weights to plot")
    n = len(expert_names)
    if n < 1:
        raise ValueError("expert_names is empty")
    if grid_points < 2:
        raise ValueError(f"grid_points must be >= 2, got {grid_points}")
    grid = np.linspace(0.0, 1.0, grid_points)
    resampled = []
    for i, ep in enumerate(episodes):
        if ep.weights.shape[1] != n:
            raise ValueError(f"episode {i} has {ep.weights.shape[1]} experts, expected {n} ({list(expert_names)})")
        prog = ep.progress()
        if ep.stamps_ns.size == 1:
            resampled.append(np.repeat(ep.weights, grid_points, axis=0))
        else:
            resampled.append(np.stack([np.interp(grid, prog, ep.weights[:, j]) for j in range(n)], axis=1))
    per_episode = np.stack(resampled)
    return RouterTrajectories(grid, per_episode, per_episode.mean(axis=0), tuple(expert_names))


def plot_router_weights(
    trajectories: RouterTrajectories, path: str | os.PathLike[str], title: str = "MoF router weights"
) -> str:
    """Save the Fig. 4 style PNG to ``path`` and return the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=120)
    try:
        for j, name in enumerate(trajectories.expert_names):
            c = colors[j % len(colors)]
            for ep in trajectories.per_episode:
                ax.plot(trajectories.grid, ep[:, j], color=c, alpha=0.25, linewidth=0.8)
            ax.plot(trajectories.grid, trajectories.mean[:, j], color=c, linewidth=2.2, label=name)
        ax.axhline(1.0 / len(trajectories.expert_names), color="0.4", linestyle=":", linewidth=1.0,
                   label="uniform")
        ax.set_xlim(0.0, 1.0)
        ax.set_ylim(0.0, max(0.5, float(trajectories.per_episode.max()) * 1.05))
        ax.set_xlabel("task progress")
        ax.set_ylabel("router weight (last 4 denoising steps)")
        ax.set_title(f"{title} ({trajectories.per_episode.shape[0]} episodes)")
        ax.legend(loc="upper right", fontsize=8, ncol=2)
        fig.tight_layout()
        fig.savefig(os.fspath(path))
    finally:
        plt.close(fig)
    return os.fspath(path)
