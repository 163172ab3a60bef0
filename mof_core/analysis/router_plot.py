"""Router weights over task progress: the paper's Fig. 4 / App. "Router Analysis" plot.

For each episode, the late-phase router weights of every chunk (window)

    w̄ = (1/L) Σ_{k=K−L}^{K−1} w_k,   L = min(4, K)   (the last 4 of the K denoising steps;
                                                    `late_phase_weights`)

are placed at the chunk's task progress

    progress = (t_chunk − t_start) / (t_end − t_start) ∈ [0, 1],

where t_start / t_end are the episode's span (``span_ns``: a rollout's start and end, so the last
chunk sits before 1) or, without one, its first and last chunk stamps (an episode with a single
chunk then sits at progress 0). `RouterEpisode.from_rollout` builds one from a closed-loop
rollout (`sim_bridge.closed_loop.EpisodeResult`: per chunk a (steps, experts) array, the chunk
stamps and the episode's duration); `RouterEpisode.from_progress` from per-window weights with
their progress (the paper's replay over demonstrations). Each episode is linearly interpolated
onto a common progress grid; the across-episode mean is the bold line, the episodes the faint
lines, and the dotted line marks the uniform weight 1/n_experts. The router modulation amplitude
and its correlation with MoF-MoE's advantage are in `mof_core.analysis.router_modulation`.
"""


from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

#: the paper's late phase: the last 4 of the 16 DDIM steps (App. "Router Analysis").
LATE_PHASE_STEPS = 4
_NS = 1_000_000_000


def late_phase_weights(per_step: Any, late_steps: int = LATE_PHASE_STEPS) -> np.ndarray:
    """(..., K, E) router weights of every denoising step → (..., E): the mean of the last
    min(late_steps, K) steps (rows on the simplex stay on it)."""
    w = np.asarray(per_step, dtype=np.float64)
    if w.ndim < 2 or w.shape[-2] < 1 or w.shape[-1] < 1:
        raise ValueError(f"router weights must be (..., denoising steps >= 1, experts >= 1), got shape {w.shape}")
    if not isinstance(late_steps, int) or isinstance(late_steps, bool) or late_steps < 1:
        raise ValueError(f"late_steps must be an integer >= 1, got {late_steps!r}")
    return w[..., -min(late_steps, w.shape[-2]):, :].mean(axis=-2)


class RolloutRouterRecord(Protocol):
    """What `RouterEpisode.from_rollout` reads of a closed-loop episode (the fields of
    `sim_bridge.closed_loop.EpisodeResult`)."""

    duration_s: float
    #: (stamp, hand-over time) of every chunk handed to the controller, s from the episode's start
    chunk_times: list[tuple[float, float]]
    #: (denoising steps, experts) of every planned chunk, in planning order
    router_weights: list[np.ndarray]


@dataclass(frozen=True)
class RouterEpisode:
    """The router weights of one episode: ``stamps_ns`` (N,), ``weights`` (N, n_experts), and
    optionally the episode's ``span_ns`` (start, end) in the stamps' clock (module docstring)."""

    stamps_ns: np.ndarray
    weights: np.ndarray
    span_ns: tuple[int, int] | None = None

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
        if self.span_ns is not None:
            start, end = (int(v) for v in self.span_ns)
            if not end > start:
                raise ValueError(f"span_ns must be (start, end) with end > start, got {self.span_ns}")
            if stamps.min() < start or stamps.max() > end:
                raise ValueError(f"chunk stamps [{stamps.min()}, {stamps.max()}] ns lie outside the episode's "
                                 f"span_ns {self.span_ns}")
            object.__setattr__(self, "span_ns", (start, end))
        order = np.argsort(stamps, kind="stable")
        object.__setattr__(self, "stamps_ns", stamps[order])
        object.__setattr__(self, "weights", weights[order])

    @classmethod
    def from_progress(cls, progress: Any, per_step: Any, late_steps: int = LATE_PHASE_STEPS) -> RouterEpisode:
        """Windows at task progress ``progress`` (N,) in [0, 1] with router weights ``per_step``
        (N, denoising steps, experts): their late-phase weights, the progress kept to 1 ns of a
        1 s span."""
        p = np.asarray(progress, dtype=np.float64)
        if p.ndim != 1 or not np.all(np.isfinite(p)) or np.any((p < 0) | (p > 1)):
            raise ValueError(f"progress must be a 1-D array of values in [0, 1], got {np.asarray(progress)!r}")
        w = np.asarray(per_step, dtype=np.float64)
        if w.ndim != 3 or w.shape[0] != p.size:
            raise ValueError(f"per_step must be (N={p.size} windows, denoising steps, experts), got shape {w.shape}")
        return cls(np.round(p * _NS).astype(np.int64), late_phase_weights(w, late_steps), span_ns=(0, _NS))

    @classmethod
    def from_rollout(cls, record: RolloutRouterRecord, late_steps: int = LATE_PHASE_STEPS) -> RouterEpisode:
        """A closed-loop episode: the i-th planned chunk's weights at the i-th hand-over's stamp,
        over the span [0, duration]. A chunk planned but never handed over (the episode ended
        while it waited out its latency) has no stamp in ``chunk_times`` and is left out."""
        n = min(len(record.chunk_times), len(record.router_weights))
        if n == 0:
            raise ValueError("the rollout recorded no chunk with router weights (a policy without a router, or no chunk)")
        shapes = {np.shape(record.router_weights[i]) for i in range(n)}
        if len(shapes) != 1 or len(next(iter(shapes))) != 2:
            raise ValueError(f"router_weights must be one (denoising steps, experts) shape for every chunk, got {sorted(shapes)}")
        per_step = np.stack([np.asarray(record.router_weights[i], dtype=np.float64) for i in range(n)])
        return cls._over_rollout([record.chunk_times[i][0] for i in range(n)], late_phase_weights(per_step, late_steps),
                                 record.duration_s)

    @classmethod
    def from_summary(cls, episode: Mapping[str, Any]) -> RouterEpisode:
        """A closed-loop episode from its JSON summary (`EpisodeResult.to_dict`, what `mof rollout
        --json` prints per episode): ``chunk_stamps_s``, ``router_late_weights_per_chunk`` and
        ``duration_s``, the same episode `from_rollout` builds from the result itself."""
        missing = [k for k in ("chunk_stamps_s", "router_late_weights_per_chunk", "duration_s") if k not in episode]
        if missing:
            raise ValueError(f"the episode summary has no {', '.join(missing)} (a policy without a router, or a "
                             "rollout of an older version)")
        if len(episode["chunk_stamps_s"]) == 0:
            raise ValueError("the rollout recorded no chunk with router weights")
        return cls._over_rollout(episode["chunk_stamps_s"], episode["router_late_weights_per_chunk"], episode["duration_s"])

    @classmethod
    def _over_rollout(cls, stamps_s: Any, late_weights: Any, duration_s: Any) -> RouterEpisode:
        """Chunks at ``stamps_s`` (s from the episode's start) with their late-phase weights, over
        the span [0, duration]: what `from_rollout` and `from_summary` both build."""
        duration = float(duration_s)
        if not (np.isfinite(duration) and duration > 0):
            raise ValueError(f"the rollout's duration_s must be > 0, got {duration_s!r}")
        stamps = np.asarray(stamps_s, dtype=np.float64)
        return cls(np.round(stamps * _NS).astype(np.int64), np.asarray(late_weights), span_ns=(0, round(duration * _NS)))

    def progress(self) -> np.ndarray:
        """Task progress of every chunk in [0, 1]."""
        start, end = self.span_ns if self.span_ns is not None else (int(self.stamps_ns[0]), int(self.stamps_ns[-1]))
        if end - start <= 0:
            return np.zeros(self.stamps_ns.size)
        return (self.stamps_ns - start) / (end - start)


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
    rows that do). An episode with one chunk is constant; before its first / after its last
    chunk's progress an episode holds its first / last weights.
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
