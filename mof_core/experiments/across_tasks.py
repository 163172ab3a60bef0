"""Across tasks: the router's modulation amplitude against MoF-MoE's advantage over the oracle
frame (the paper's App. figure, Spearman ρ = +0.75, p = 0.020 over its n = 9 tasks).

    mof experiment --across docs/experiments/lift_tray docs/experiments/serving … --out DIR
                   [--page docs/experiments.md]

Each experiment directory is one task's `mof experiment`. It is merged first
(`closed_loop.merge`: the cells finished so far) and gives, per task,

* the oracle frame and MoF-MoE's advantage over it, Δ = p̄_MoF-MoE − p̄_oracle ± SE
  (``delta_to_oracle``, `closed_loop.oracle_comparison`);
* the modulation amplitude of MoF-MoE's router over its evaluation rollouts
  (`mof_core.analysis.router_modulation.modulation_amplitude`, 10 progress bins).

A task whose experiment has no finished ``mof_moe`` cell, no single-frame DP, MoF-MoE and the
oracle frame both at 0 % (or both at 100 %: `closed_loop.both_at_bound`, an advantage of 0 that
no episode could have moved), or router weights that fill fewer than two progress bins is listed
with the reason and left out of ρ. Spearman's ρ over
the remaining tasks (`spearman_amplitude_vs_advantage`) needs at least 3 of them, with neither
axis constant; otherwise ``spearman`` holds the reason instead. Writes ``DIR/across.json`` and,
with at least one usable task, the scatter ``DIR/router_modulation.png``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mof_core.analysis.router_modulation import plot_amplitude_vs_advantage, spearman_amplitude_vs_advantage
from mof_core.experiments.closed_loop import ROUTER_VARIANT, _write_json, both_at_bound, merge

ACROSS_FILE = "across.json"
ACROSS_PLOT = "router_modulation.png"


def task_row(results: dict[str, Any], directory: str | Path) -> dict[str, Any]:
    """One task's entry from its merged results: oracle, MoF-MoE's advantage ± SE, the router's
    amplitude, and ``excluded`` (why it cannot enter ρ, or None)."""
    variants = results["variants"]
    moe = variants.get(ROUTER_VARIANT, {})
    router = results.get("router") or {}
    row: dict[str, Any] = {"task": results["settings"]["task"], "dir": str(directory), "oracle": results["oracle_frame"],
                           "advantage": moe.get("delta_to_oracle"), "advantage_sem": moe.get("delta_to_oracle_sem"),
                           "amplitude": router.get("amplitude"), "mof_moe_seeds": len(moe.get("seeds", [])),
                           "oracle_seeds": len(variants.get(results["oracle_frame"], {}).get("seeds", [])),
                           "missing_cells": len(results["missing_cells"])}  # fmt: skip
    if not moe:
        row["excluded"] = f"no finished {ROUTER_VARIANT} cell"
    elif results["oracle_frame"] is None:
        row["excluded"] = "no single-frame DP (dp_<frame>) cell: no oracle frame"
    elif bound := both_at_bound(moe, variants[results["oracle_frame"]]):
        row["excluded"] = f"{ROUTER_VARIANT} and the oracle frame {bound}: no advantage to rank"
    elif row["amplitude"] is None:
        row["excluded"] = f"no router amplitude: {router.get('error', 'no router analysis')}"
    else:
        row["excluded"] = None
    return row


def across_tasks(directories: Sequence[str | Path], out: str | Path) -> dict[str, Any]:
    """Merge every task's experiment, correlate the amplitude with the advantage across the usable
    tasks, write ``OUT/across.json`` (and the scatter); returns the same dict. ValueError for no
    directory or two experiments of one task (their points would not be independent tasks)."""
    if not directories:
        raise ValueError("--across needs at least one experiment directory")
    rows = [task_row(merge(d), d) for d in directories]
    tasks = [r["task"] for r in rows]
    repeated = sorted({t for t in tasks if tasks.count(t) > 1})
    if repeated:
        raise ValueError(f"two experiments of the same task ({', '.join(repeated)}): give one directory per task")
    usable = [r for r in rows if r["excluded"] is None]
    amplitude = {r["task"]: float(r["amplitude"]) for r in usable}
    advantage = {r["task"]: float(r["advantage"]) for r in usable}
    try:
        rho = spearman_amplitude_vs_advantage(amplitude, advantage)
        spearman: dict[str, Any] = {"rho": rho.rho, "p_value": rho.p_value, "n": rho.n, "tasks": list(rho.tasks)}
    except ValueError as exc:  # fewer than 3 usable tasks, or a constant axis
        spearman = {"error": str(exc), "n": len(usable), "tasks": sorted(amplitude)}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"tasks": rows, "spearman": spearman, "paper": {"rho": 0.75, "p_value": 0.020, "n": 9}}
    if usable:
        result["plot"] = plot_amplitude_vs_advantage(amplitude, advantage, out / ACROSS_PLOT,
                                                     title="Router modulation vs MoF-MoE advantage, this project's tasks")
    _write_json(out / ACROSS_FILE, result)
    return result


def format_across(result: dict[str, Any]) -> str:
    """Markdown: a row per task (oracle, advantage ± SE in points, amplitude, seeds), then ρ or
    why there is none, beside the paper's figure."""
    lines = ["| task | oracle frame | MoF-MoE − oracle (points) | router amplitude | seeds (MoF-MoE / oracle) | in ρ |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in result["tasks"]:
        advantage = "–" if r["advantage"] is None else f"{100 * r['advantage']:+.1f} ± {100 * (r['advantage_sem'] or 0.0):.1f}"
        amplitude = "–" if r["amplitude"] is None else f"{r['amplitude']:.4f}"
        used = "yes" if r["excluded"] is None else f"no: {r['excluded']}"
        lines.append(f"| {r['task']} | {r['oracle'] or '–'} | {advantage} | {amplitude} | "
                     f"{r['mof_moe_seeds']} / {r['oracle_seeds']} | {used} |")
    s, paper = result["spearman"], result["paper"]
    lines.append("")
    if "rho" in s and math.isfinite(s["rho"]):
        lines.append(f"Spearman ρ (amplitude vs advantage) = {s['rho']:+.2f}, p = {s['p_value']:.3f}, n = {s['n']} tasks "
                     f"(the paper: ρ = {paper['rho']:+.2f}, p = {paper['p_value']:.3f}, n = {paper['n']}).")
    else:
        lines.append(f"No Spearman ρ: {s.get('error', 'undefined')} (the paper: ρ = {paper['rho']:+.2f} over "
                     f"n = {paper['n']} tasks).")
    return "\n".join(lines)
