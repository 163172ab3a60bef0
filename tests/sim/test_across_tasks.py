"""`mof experiment --across`: each task's experiment merged, MoF-MoE's router amplitude against its
advantage over the oracle frame, Spearman's ρ across the tasks that have both, the page's block."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import spearmanr

from mof_core.cli import main
from mof_core.experiments.across_tasks import across_tasks, format_across
from mof_core.experiments.closed_loop import CELL_FILE, SETTINGS_FILE, ExperimentSettings, cell_dir
from mof_core.experiments.page import ACROSS_BLOCK, begin_marker, end_marker

EXPERTS = ["base_rel", "left", "right", "rel_traj"]


def _experiment(root: Path, task: str, rates: dict[str, float], swing: float, seed: int) -> Path:
    """A one-seed experiment of ``task`` with these success rates; a mof_moe cell (if in ``rates``)
    whose router hands weight from the first expert to the second by ``swing`` over the episode."""
    out = root / task
    settings = ExperimentSettings(task=task, variants=tuple(rates), seeds=(0,), preset="tiny")
    out.mkdir(parents=True)
    (out / SETTINGS_FILE).write_text(json.dumps(settings.to_dict()))
    rng = np.random.default_rng(seed)
    for name, rate in rates.items():
        d = cell_dir(out, name, 0)
        d.mkdir(parents=True)
        cell = {"variant": name, "seed": 0, "success_rate": rate, "train_s": 1.0, "eval_s": 1.0,
                "pooled_success_rate": rate, "pooled_se": math.sqrt(rate * (1 - rate) / 20)}  # fmt: skip
        if name == "mof_moe":
            stamps = np.arange(0.0, 10.0, 0.5)
            progress = stamps / 10.0
            late = np.full((stamps.size, 4), 0.25) + 0.01 * rng.random((stamps.size, 4))
            late[:, 0] += swing * (0.5 - progress)
            late[:, 1] -= swing * (0.5 - progress)
            late /= late.sum(axis=1, keepdims=True)
            episode = {"seed": 0, "duration_s": 10.0, "chunk_stamps_s": stamps.tolist(),
                       "router_late_weights_per_chunk": late.tolist(), "expert_names": EXPERTS}  # fmt: skip
            (d / "eval").mkdir()
            (d / "eval" / "step_0000006.json").write_text(json.dumps({"per_episode": [episode]}))
            cell["per_checkpoint"] = [{"checkpoint": "step_0000006", "step": 6}]
        (d / CELL_FILE).write_text(json.dumps(cell))
    return out


def test_the_amplitude_is_correlated_with_the_advantage_across_tasks(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    # advantages +0.10, -0.05, +0.20 over the oracle (dp_left); swings 0.2, 0.05, 0.3: ranks agree
    dirs = [_experiment(tmp_path, "lift_tray", {"dp_base": 0.5, "dp_left": 0.6, "mof_moe": 0.7}, 0.2, 0),
            _experiment(tmp_path, "serving", {"dp_left": 0.7, "dp_right": 0.5, "mof_moe": 0.65}, 0.05, 1),
            _experiment(tmp_path, "pouring", {"dp_left": 0.2, "mof_moe": 0.4}, 0.3, 2)]  # fmt: skip
    result = across_tasks(dirs, tmp_path / "across")
    rows = {r["task"]: r for r in result["tasks"]}
    assert [r["task"] for r in result["tasks"]] == ["lift_tray", "serving", "pouring"]
    assert all(r["excluded"] is None and r["oracle"] == "dp_left" for r in rows.values())
    for task, advantage in (("lift_tray", 0.1), ("serving", -0.05), ("pouring", 0.2)):
        assert rows[task]["advantage"] == pytest.approx(advantage)
        merged = json.loads((tmp_path / task / "results.json").read_text())  # each experiment was merged
        assert rows[task]["amplitude"] == pytest.approx(merged["router"]["amplitude"])
        assert rows[task]["advantage_sem"] == pytest.approx(merged["variants"]["mof_moe"]["delta_to_oracle_sem"])
    amplitudes = [rows[t]["amplitude"] for t in ("lift_tray", "serving", "pouring")]
    assert amplitudes[1] < amplitudes[0] < amplitudes[2]  # the swing sets the amplitude's order
    expected = spearmanr(amplitudes, [0.1, -0.05, 0.2])
    assert result["spearman"]["rho"] == pytest.approx(1.0) == pytest.approx(float(expected.statistic))
    # three tasks in order: 2 of the 3! pairings are as extreme (the t approximation would say 0)
    assert result["spearman"]["n"] == 3 and result["spearman"]["p_value"] == pytest.approx(1 / 3)
    assert json.loads((tmp_path / "across" / "across.json").read_text()) == json.loads(json.dumps(result))
    assert (tmp_path / "across" / "router_modulation.png").read_bytes().startswith(b"\x89PNG")
    text = format_across(result)
    assert "| serving | dp_left | -5.0 ± " in text and "Spearman ρ (amplitude vs advantage) = +1.00" in text

    # the command, with the page's block; the rest of the page is kept
    page = tmp_path / "docs" / "experiments.md"
    page.parent.mkdir()
    page.write_text("# Results\n\nBy hand.\n")
    argv = ["experiment", "--across", *map(str, dirs), "--out", str(tmp_path / "across"), "--page", str(page)]
    assert main(argv) == 0
    assert "Spearman ρ" in capsys.readouterr().out
    written = page.read_text()
    assert written.startswith("# Results\n\nBy hand.\n\n" + begin_marker(ACROSS_BLOCK))
    block = written[written.index(begin_marker(ACROSS_BLOCK)) : written.index(end_marker(ACROSS_BLOCK))]
    assert text in block and "mof experiment --across" in block
    assert (page.parent / "img" / "experiment_across_tasks.png").is_file()


def test_a_task_without_what_rho_needs_is_listed_with_the_reason(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    dirs = [_experiment(tmp_path, "lift_tray", {"dp_left": 0.6, "mof_moe": 0.7}, 0.2, 0),
            _experiment(tmp_path, "serving", {"dp_left": 0.7, "mof_ensemble": 0.65}, 0.0, 1),  # no mof_moe
            _experiment(tmp_path, "pouring", {"mof_moe": 0.4}, 0.3, 2)]  # no single-frame DP  # fmt: skip
    result = across_tasks(dirs, tmp_path / "across")
    excluded = {r["task"]: r["excluded"] for r in result["tasks"]}
    assert excluded["lift_tray"] is None
    assert "no finished mof_moe cell" in excluded["serving"] and "no oracle frame" in excluded["pouring"]
    assert "rho" not in result["spearman"] and "at least 3 tasks" in result["spearman"]["error"]
    assert "No Spearman ρ: a rank correlation needs at least 3 tasks" in format_across(result)
    # a task that no variant solves: MoF-MoE and its oracle at 0 % give an advantage of 0 ± 0
    floor = across_tasks([*dirs[:1], _experiment(tmp_path / "floor", "pouring", {"dp_left": 0.0, "mof_moe": 0.0}, 0.3, 3)],
                         tmp_path / "across_floor")
    assert floor["tasks"][1]["excluded"] == "mof_moe and the oracle frame both at 0 %: no advantage to rank"
    assert floor["tasks"][1]["amplitude"] > 0  # excluded for its advantage, not for a missing router
    # one experiment per task, and --across alone
    with pytest.raises(ValueError, match="same task"):
        across_tasks([dirs[0], dirs[0]], tmp_path / "again")
    assert main(["experiment", "--across", str(dirs[0]), "--merge", "--out", str(tmp_path / "x")]) == 2
    assert "--across takes experiment directories only" in capsys.readouterr().err
    assert main(["experiment", "--across", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]) == 2
    assert "holds no experiment" in capsys.readouterr().err
