"""The router analysis of an experiment, in one call: per task the Fig. 4 plot and the modulation
amplitude of MoF-MoE's evaluation rollouts, across tasks the amplitude against MoF-MoE's
advantage over the oracle frame (`mof_core.analysis.router_plot`,
`mof_core.analysis.router_modulation`).

    report = router_report({"lift_tray": episodes, ...}, expert_names, out_dir,
                           advantage={"lift_tray": 0.05, ...})

writes ``router_<task>.png`` for every task and, with advantages, ``router_modulation.png``,
and returns a JSON-friendly dict: per task the episodes, windows, amplitude, the binned means
(10 bins × experts, None for an empty bin) and the plot's path; ``spearman`` {rho, p_value, n,
tasks} or, with fewer than 3 tasks or a constant axis, {"error": why}.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from mof_core.analysis.router_modulation import (
    N_PROGRESS_BINS,
    binned_router_weights,
    modulation_amplitude,
    plot_amplitude_vs_advantage,
    spearman_amplitude_vs_advantage,
)
from mof_core.analysis.router_plot import RouterEpisode, plot_router_weights, router_trajectories

_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def router_report(
    episodes_by_task: Mapping[str, Sequence[RouterEpisode]],
    expert_names: Sequence[str],
    out_dir: str | Path,
    advantage: Mapping[str, float] | None = None,
    n_bins: int = N_PROGRESS_BINS,
) -> dict[str, Any]:
    """See the module docstring. Every task needs at least one episode."""
    if not episodes_by_task:
        raise ValueError("no tasks to analyse")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tasks: dict[str, Any] = {}
    amplitude: dict[str, float] = {}
    for task, episodes in episodes_by_task.items():
        if not episodes:
            raise ValueError(f"task {task!r} has no episodes with router weights")
        png = plot_router_weights(router_trajectories(episodes, expert_names), out / f"router_{_SAFE.sub('_', task)}.png",
                                  title=f"MoF-MoE router, {task}")
        binned = binned_router_weights(episodes, n_bins)
        amplitude[task] = modulation_amplitude(episodes, n_bins)
        tasks[task] = {
            "episodes": len(episodes),
            "windows": int(binned.counts.sum()),
            "amplitude": amplitude[task],
            "binned_mean": [None if c == 0 else [round(float(v), 6) for v in row]
                            for row, c in zip(binned.mean, binned.counts)],
            "plot": png,
        }
    report: dict[str, Any] = {"expert_names": list(expert_names), "n_bins": n_bins, "tasks": tasks}
    if advantage is not None:
        report["advantage"] = {t: float(advantage[t]) for t in tasks if t in advantage}
        try:
            rho = spearman_amplitude_vs_advantage(amplitude, advantage)
            report["spearman"] = {"rho": rho.rho, "p_value": rho.p_value, "n": rho.n, "tasks": list(rho.tasks)}
        except ValueError as exc:
            report["spearman"] = {"error": str(exc)}
        if report["advantage"]:
            report["modulation_plot"] = plot_amplitude_vs_advantage(amplitude, advantage, out / "router_modulation.png")
    return report


def rollout_router_summary(task: str, episodes: Sequence[Mapping[str, Any]], out_dir: str | Path,
                           advantage: float | None = None) -> dict[str, Any]:
    """`router_report` of one task's closed-loop episodes given as their JSON summaries
    (`EpisodeResult.to_dict`: what ``mof rollout --json`` prints and ``mof experiment`` saves):
    the episodes that recorded router weights, the Fig. 4 plot in `out_dir`, and
    {expert_names, n_bins, episodes, windows, amplitude, binned_mean, plot} (``advantage``, the
    policy's advantage over the oracle frame, also draws ``router_modulation.png``). ValueError
    when no episode recorded router weights, or when their chunks fill fewer than 2 progress bins."""
    with_router = [e for e in episodes if e.get("chunk_stamps_s")]
    if not with_router:
        raise ValueError("no episode recorded router weights (the policy has no router)")
    names = list(with_router[0]["expert_names"])
    report = router_report({task: [RouterEpisode.from_summary(e) for e in with_router]}, names, out_dir,
                           advantage=None if advantage is None else {task: advantage})
    per_task = report["tasks"][task]
    return {"expert_names": names, "n_bins": report["n_bins"], "episodes": per_task["episodes"],
            "windows": per_task["windows"], "amplitude": per_task["amplitude"],
            "binned_mean": per_task["binned_mean"], "plot": per_task["plot"]}  # fmt: skip
