"""`mof experiment`: variants trained on the same demonstrations, their last checkpoints rolled out
on held-out seeds; results.json, the Markdown table and the bar chart; resuming skips finished
work; the oracle frame is the best single-frame DP.

The end-to-end test is the command at its smallest (tiny model, 6 steps, 2 demonstrations, two
1-s episodes per checkpoint): it checks what is written and what a second run does not redo, not
success rates (a 6-step policy succeeds at nothing).
"""

from __future__ import annotations

import json
import math
import os
import shlex
import subprocess
from pathlib import Path

import numpy as np
import pytest

from mof_core.cli import main
from mof_core.experiments.closed_loop import (
    CELL_FILE,
    MAIN_JOB_OVERRIDES,
    SETTINGS_FILE,
    ExperimentSettings,
    ablation_comparison,
    annotate_comparisons,
    both_at_bound,
    bound_limit,
    cell_dir,
    comparison_sem,
    format_claims,
    format_table,
    merge,
    oracle_comparison,
    paper_claims,
    parse_cell,
)
from mof_core.experiments.page import begin_marker, end_marker
from sim_bridge.tasks import EVAL_SEEDS

TINY = ["--preset", "tiny", "--set", "policy.horizon=8", "--set", "policy.n_action_steps=4",
        "--set", "policy.scheduler.num_train_timesteps=20", "--set", "policy.scheduler.num_inference_steps=4",
        "--set", "train.batch_size=8", "--set", "train.warmup_steps=1"]  # fmt: skip
VARIANTS = ["mof_ensemble", "dp_left"]


def _command(out: Path, *extra: str) -> list[str]:
    return ["experiment", "--task", "lift_tray", "--variants", *VARIANTS, "--seeds", "0", "--steps", "6",
            "--checkpoint-every", "3", "--last-k", "2", "--episodes", "2", "--episode-time", "1.0",
            "--demo-episodes", "2", *TINY, "--out", str(out), "--no-progress", *extra]  # fmt: skip


def _mtimes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in sorted(root.rglob("*")) if p.is_file()}


def test_experiment_writes_results_table_chart_and_resumes(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "exp"
    assert main(_command(out, "--json")) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    results = json.loads((out / "results.json").read_text())
    assert printed == results
    assert list(results["variants"]) == VARIANTS and results["missing_cells"] == []
    s = results["settings"]
    assert (s["task"], s["steps"], s["last_k"], s["episodes"], s["preset"], s["seeds"]) == ("lift_tray", 6, 2, 2, "tiny", [0])
    assert s["overrides"][: len(MAIN_JOB_OVERRIDES)] == list(MAIN_JOB_OVERRIDES)  # the main job's, then ours
    assert results["eval_seeds"] == [EVAL_SEEDS.start, EVAL_SEEDS.start + 1]
    assert results["oracle_frame"] == "dp_left" and results["worst_frame"] == "dp_left"  # the only single-frame DP
    data = set()
    for name in VARIANTS:
        v = results["variants"][name]
        cell = results["cells"][name]["0"]
        assert v["seeds"] == [0] and v["per_seed"] == {"0": cell["success_rate"]} and v["success_rate_sem"] == 0.0
        assert math.isclose(v["delta_to_oracle"], v["success_rate"] - results["variants"]["dp_left"]["success_rate"])
        # the last 2 checkpoints (of 3, 6), each on the same two held-out seeds; the cell's rate is their mean
        assert [r["step"] for r in cell["per_checkpoint"]] == [3, 6] and cell["train"]["trained_steps"] == 6
        rates = []
        for row in cell["per_checkpoint"]:
            saved = json.loads((cell_dir(out, name, 0) / "eval" / f"step_{row['step']:07d}.json").read_text())
            assert [e["seed"] for e in saved["per_episode"]] == results["eval_seeds"]
            assert saved["successes"] == sum(e["success"] for e in saved["per_episode"]) == row["successes"]
            assert all(e["mean_latency_s"] == 0.25 for e in saved["per_episode"])  # the fixed latency
            rates.append(row["success_rate"])
        assert math.isclose(cell["success_rate"], sum(rates) / len(rates))
        # what it trained: PRESET:VARIANT with the task's objects, the overrides and the settings' steps
        ckpt = json.loads((cell_dir(out, name, 0) / "checkpoints" / "step_0000006" / "config.json").read_text())
        run = ckpt["run"]
        assert run["name"] == f"tiny:{name}" and run["policy"]["objects"] == ["tray"]
        assert run["policy"]["horizon"] == 8 and run["policy"]["scheduler"]["num_inference_steps"] == 4
        assert (run["train"]["steps"], run["train"]["seed"], run["train"]["batch_size"]) == (6, 0, 8)
        data.add(ckpt["extra"]["data"])
    assert data == {str((out / "demos").resolve())}  # one store for every variant
    assert json.loads((out / "demos.json").read_text())["episodes"] == 2
    table = (out / "results.md").read_text()
    rows = {line.split("|")[1].strip(): line for line in table.splitlines() if line.startswith("| ")}
    assert set(VARIANTS) <= set(rows) and all("±" in rows[n] for n in VARIANTS) and "oracle" in rows["dp_left"]
    # one training seed: the error shown is the SE over the 2 held-out episodes, each episode's
    # success averaged over the 2 checkpoints (read back from the eval records)
    for name in VARIANTS:
        cell = results["cells"][name]["0"]
        p = cell["pooled_success_rate"]
        assert math.isclose(cell["pooled_se"], math.sqrt(p * (1 - p) / 4))  # 2 checkpoints × 2 episodes
        q = np.zeros(2)
        for row in cell["per_checkpoint"]:
            saved = json.loads((cell_dir(out, name, 0) / "eval" / f"{row['checkpoint']}.json").read_text())
            q += [e["success"] / 2 for e in saved["per_episode"]]
        se = float(np.sqrt(np.sum((q - q.mean()) ** 2)) / 2)
        assert results["variants"][name]["episode_sem"] == pytest.approx(se)
        limit = bound_limit(p, 4)  # at 0 % or 100 % the exact bound over its 4 rollouts
        bound = "" if limit is None else f" ({'≤' if p == 0 else '≥'} {100 * limit:.1f}, 95 %)"
        shown = f"| {100 * p:.1f} ± {100 * se:.1f}" + (" (episodes, 1 seed)" if se > 0 else "") + bound + " |"
        assert shown in rows[name], rows[name]
    png = (out / "results.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 1000

    # a second run: nothing is trained, evaluated or generated again
    before = _mtimes(out / "cells") | {"demos.json": (out / "demos.json").stat().st_mtime_ns}
    assert main(_command(out)) == 0
    assert "| dp_left |" in capsys.readouterr().out
    assert _mtimes(out / "cells") | {"demos.json": (out / "demos.json").stat().st_mtime_ns} == before

    # an interrupted cell: training resumes from its latest checkpoint, only the missing checkpoint is evaluated
    from mof_core.train.checkpoint import point_latest

    left = cell_dir(out, "dp_left", 0)
    for path in (left / CELL_FILE, left / "eval" / "step_0000006.json"):
        path.unlink()
    import shutil

    shutil.rmtree(left / "checkpoints" / "step_0000006")
    point_latest(left, left / "checkpoints" / "step_0000003")
    before = _mtimes(out / "cells")
    assert main(_command(out)) == 0
    after = _mtimes(out / "cells")
    # the resumed run rewrites its run_config.json and appends to metrics.jsonl; nothing else changes
    kept = [k for k in before if k not in ("dp_left/seed_0/metrics.jsonl", "dp_left/seed_0/run_config.json")]
    assert len(kept) == len(before) - 2
    assert all(after[k] == before[k] for k in kept), "finished work was redone"
    assert json.loads((left / CELL_FILE).read_text())["train"]["trained_steps"] == 3
    assert (left / "eval" / "step_0000006.json").exists()
    capsys.readouterr()

    # other settings in the same directory are refused, and nothing is written
    settings_before = (out / SETTINGS_FILE).read_text()
    assert main([*_command(out)[:9], "9", *_command(out)[10:]]) == 2  # --steps 9
    assert "settings differ" in capsys.readouterr().err
    assert (out / SETTINGS_FILE).read_text() == settings_before
    assert main(["experiment", "--merge", "--out", str(tmp_path / "nothing")]) == 2
    capsys.readouterr()

    # the results page: the command writes its block (table, claims, command, plots) and keeps the rest
    page = tmp_path / "docs" / "experiments.md"
    page.parent.mkdir()
    page.write_text("# Results\n\nA reading of the numbers, by hand.\n")
    assert main(["experiment", "--merge", "--out", str(out), "--page", str(page)]) == 0
    merged = json.loads((out / "results.json").read_text())
    text = page.read_text()
    assert text.startswith("# Results\n\nA reading of the numbers, by hand.\n\n" + begin_marker("lift_tray"))
    block = text[text.index(begin_marker("lift_tray")) : text.index(end_marker("lift_tray"))]
    assert format_table(merged) in block
    command = block.split("```bash\n", 1)[1].split("\n```", 1)[0]
    argv = shlex.split(command)
    assert argv[:4] == ["mof", "experiment", "--task", "lift_tray"]
    assert argv[argv.index("--variants") + 1 : argv.index("--seeds")] == VARIANTS
    for flag, value in (("--steps", "6"), ("--last-k", "2"), ("--episodes", "2"), ("--preset", "tiny"),
                        ("--episode-time", "1.0"), ("--demo-episodes", "2"), ("--out", str(out))):
        assert argv[argv.index(flag) + 1] == value, flag
    assert [argv[i + 1] for i, a in enumerate(argv) if a == "--set"] == TINY[3::2]  # ours, not the main job's
    assert "Guard latches (of 4 episodes, per seed): mof_ensemble " in block
    assert (page.parent / "img" / "experiment_lift_tray.png").read_bytes() == (out / "results.png").read_bytes()
    # again, with the block edited and text after it: the block is replaced, the text kept
    page.write_text(text.replace(end_marker("lift_tray"), "a stale line\n" + end_marker("lift_tray")) + "\nAfter.\n")
    assert main(["experiment", "--merge", "--out", str(out), "--page", str(page)]) == 0
    assert page.read_text() == text + "\nAfter.\n"
    assert main(["experiment", "--out", str(out), "--page", str(page)]) == 2  # --page needs --merge
    assert "--page goes with --merge" in capsys.readouterr().err

    # the records docs/experiments/.gitignore keeps under version control suffice: a copy of them
    # alone (no weights, no demonstrations) merges to the same results and resumes without training
    kept = _version_controlled(out)
    assert kept and not any(f.startswith("demos/") or "/checkpoints/" in f or f.endswith(("/latest", ".lock"))
                            for f in kept)
    for name in VARIANTS:
        assert {f"cells/{name}/seed_0/cell.json", f"cells/{name}/seed_0/eval/step_0000003.json",
                f"cells/{name}/seed_0/eval/step_0000006.json"} <= set(kept)
    assert {"settings.json", "demos.json", "results.json", "results.md", "results.png"} <= set(kept)
    records = tmp_path / "records"
    for f in kept:
        (records / f).parent.mkdir(parents=True, exist_ok=True)
        (records / f).write_bytes((out / f).read_bytes())
    assert merge(records) == merge(out)
    before = _mtimes(records / "cells")
    assert main(_command(records)) == 0
    assert _mtimes(records / "cells") == before and not (records / "demos").exists()
    capsys.readouterr()


def _version_controlled(out: Path) -> list[str]:
    """The files of an experiment directory that ``docs/experiments/.gitignore`` keeps, were it
    ``docs/experiments/lift_tray`` (asked of git itself: ``git check-ignore --no-index``)."""
    repo = Path(__file__).resolve().parents[2]
    inside = subprocess.run(["git", "-C", str(repo), "rev-parse", "--is-inside-work-tree"], capture_output=True, text=True)
    if inside.returncode != 0 or not (repo / "docs" / "experiments" / ".gitignore").exists():
        pytest.skip("not a git checkout of the repository: the ignore rules cannot be asked")
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    asked = "".join(f"docs/experiments/lift_tray/{f}\n" for f in files)
    proc = subprocess.run(["git", "-C", str(repo), "check-ignore", "--no-index", "--stdin"], input=asked,
                          capture_output=True, text=True)
    assert proc.returncode in (0, 1), proc.stderr  # 0: some are ignored, 1: none, 128: an error
    ignored = {line.removeprefix("docs/experiments/lift_tray/") for line in proc.stdout.splitlines()}
    assert any(f.startswith("cells/") and "/checkpoints/" in f for f in ignored)  # the weights are not kept
    return [f for f in files if f not in ignored]


def test_oracle_is_the_best_single_frame_dp_and_deltas_carry_both_errors() -> None:
    variants = {  # synthetic per-variant means ± SE over seeds
        "mof_moe": (0.75, 0.03), "dp_base": (0.40, 0.05), "dp_left": (0.70, 0.02), "dp_right": (0.50, 0.04),
        "moe_dp": (0.90, 0.01),  # MoE in the conditioning pathway: not a single-frame DP
        "dp_left+no_aux": (0.95, 0.01),  # not a plain dp_<frame> either
    }
    res = oracle_comparison({k: {"success_rate": m, "success_rate_sem": e} for k, (m, e) in variants.items()})
    assert res["oracle"] == "dp_left" and res["worst"] == "dp_base"
    assert math.isclose(res["worst_minus_oracle"], -0.30)
    moe = res["delta_to_oracle"]["mof_moe"]
    assert math.isclose(moe["delta"], 0.05) and math.isclose(moe["delta_sem"], math.hypot(0.03, 0.02))
    assert res["delta_to_oracle"]["dp_left"] == {"delta": 0.0, "delta_sem": 0.0}
    assert math.isclose(res["delta_to_oracle"]["moe_dp"]["delta"], 0.20)
    none = oracle_comparison({"mof_moe": {"success_rate": 0.5, "success_rate_sem": 0.1}})
    assert none["oracle"] is None and none["delta_to_oracle"] == {}


def test_an_ablation_is_compared_with_the_variant_it_ablates() -> None:
    """``BASE+modifier`` against ``BASE`` (the part before the last ``+``), as the paper's Table 3
    reports its ablations; none where the base did not run."""
    variants = {k: {"success_rate": m, "success_rate_sem": e} for k, (m, e) in {
        "mof_moe": (0.85, 0.05), "mof_moe+ortho_proj": (0.30, 0.10), "mof_moe+ortho_proj+no_aux": (0.20, 0.0),
        "mof_ensemble+ortho_proj": (0.0, 0.0), "dp_left": (0.6, 0.1)}.items()}
    res = ablation_comparison(variants)
    assert set(res) == {"mof_moe+ortho_proj", "mof_moe+ortho_proj+no_aux"}  # mof_ensemble did not run
    ortho = res["mof_moe+ortho_proj"]
    assert ortho["base"] == "mof_moe" and math.isclose(ortho["delta"], -0.55)
    assert math.isclose(ortho["delta_sem"], math.hypot(0.05, 0.10))
    nested = res["mof_moe+ortho_proj+no_aux"]
    assert nested["base"] == "mof_moe+ortho_proj" and math.isclose(nested["delta"], -0.10)


def test_the_papers_claims_are_judged_by_their_standard_errors() -> None:
    """Q1 (oracle − worst frame), Q2 (MoF against the oracle) and Q3 (the projection against
    its base) with Δ ± SE and the 2-SE verdict; the other ablations reported with theirs."""
    variants = {k: {"success_rate": m, "success_rate_sem": e} for k, (m, e) in {
        "dp_base": (0.70, 0.05), "dp_left": (0.60, 0.05), "dp_base_rel": (0.25, 0.05),
        "mof_moe": (0.75, 0.04),  # +5 ± 6.4 over the oracle: not resolved, so Q2 holds "within the errors"
        "mof_ensemble": (0.95, 0.02),  # +25 ± 5.4: beats it
        "mof_moe+ortho_proj": (0.70, 0.04),  # −5 ± 5.7: not resolved, so Q3 is not shown for MoE
        "mof_ensemble+ortho_proj": (0.0, 0.0),  # −95 ± 2: holds
        "mof_moe+no_aux": (0.90, 0.01), "mof_moe+canonical_left": (0.74, 0.04)}.items()}
    comparison = annotate_comparisons(variants)
    claims = {(c["claim"], c.get("variant")): c for c in paper_claims(variants, comparison["oracle"], comparison["worst"])}
    q1 = claims[("Q1", None)]
    assert math.isclose(q1["delta"], 0.45) and math.isclose(q1["delta_sem"], math.hypot(0.05, 0.05)) and q1["holds"]
    moe, ens = claims[("Q2", "mof_moe")], claims[("Q2", "mof_ensemble")]
    assert moe["verdict"] == "not resolved" and moe["holds"] and not moe["beats"]
    assert ens["verdict"] == "positive" and ens["holds"] and ens["beats"]
    assert not claims[("Q3", "mof_moe+ortho_proj")]["holds"] and claims[("Q3", "mof_ensemble+ortho_proj")]["holds"]
    assert claims[("ablation", "mof_moe+no_aux")]["verdict"] == "positive"
    assert claims[("ablation", "mof_moe+canonical_left")]["verdict"] == "not resolved"
    text = "\n".join(format_claims(list(claims.values())))
    assert "**Q1**" in text and "+45.0 ± 7.1 points: **holds**" in text and "holds (within the errors)" in text
    assert "the Gram-Schmidt projection hurts mof_moe: -5.0 ± 5.7 points: **not resolved**" in text
    # a worse MoF than the oracle beyond 2 SE fails Q2
    variants["mof_moe"].update(delta_to_oracle=-0.20, delta_to_oracle_sem=0.05)
    worse = [c for c in paper_claims(variants, "dp_base", "dp_base_rel") if c.get("variant") == "mof_moe" and c["claim"] == "Q2"]
    assert worse[0]["verdict"] == "negative" and not worse[0]["holds"]


def test_a_comparison_of_two_variants_at_0_or_100_percent_is_not_a_test() -> None:
    """Every rollout of both failed (or both succeeded): Δ = 0 ± 0, which neither holds nor fails
    a claim (a task too hard at this scale would otherwise "hold" Q2 within the errors)."""
    variants = {k: {"success_rate": m, "success_rate_sem": 0.0} for k, m in {
        "dp_base": 0.0, "dp_left": 0.0, "mof_moe": 0.0, "mof_ensemble": 0.05, "mof_moe+ortho_proj": 0.0,
        "mof_moe+no_aux": 1.0, "mof_ensemble+ortho_proj": 0.0}.items()}
    comparison = annotate_comparisons(variants)
    claims = {(c["claim"], c.get("variant")): c for c in paper_claims(variants, "dp_base", "dp_left")}
    assert [both_at_bound(variants["mof_moe"], variants["dp_base"]), both_at_bound(variants["mof_moe"], variants["mof_ensemble"])] == \
        ["both at 0 %", None]
    assert both_at_bound({"success_rate": 1.0}, {"success_rate": 1.0}) == "both at 100 %"
    for key in (("Q1", None), ("Q2", "mof_moe"), ("Q3", "mof_moe+ortho_proj")):
        assert claims[key]["verdict"] == "not tested" and not claims[key]["holds"] and claims[key]["bound"] == "both at 0 %"
    assert not claims[("Q2", "mof_moe")]["beats"]
    # one side off the bound: an ordinary comparison (an SE of 0 with Δ ≠ 0 counts)
    assert claims[("Q2", "mof_ensemble")]["verdict"] == "positive" and claims[("Q2", "mof_ensemble")]["bound"] is None
    assert claims[("Q3", "mof_ensemble+ortho_proj")]["verdict"] == "negative"
    assert claims[("ablation", "mof_moe+no_aux")]["verdict"] == "positive"
    text = "\n".join(format_claims(list(claims.values())))
    assert "- **Q2**, mof_moe matches or beats the oracle frame (dp_base): both at 0 %: **not tested**" in text
    assert "holds" not in text.split("mof_moe matches")[1].split("\n")[0]
    assert comparison["oracle"] in ("dp_base", "dp_left")


def test_merge_means_and_standard_errors_over_seeds(tmp_path: Path) -> None:
    settings = ExperimentSettings(task="lift_tray", variants=("dp_base", "dp_left", "mof_moe"), seeds=(0, 1, 2),
                                  preset="tiny")
    (tmp_path / SETTINGS_FILE).write_text(json.dumps(settings.to_dict()))
    rates = {"dp_base": [0.2, 0.3, 0.4], "dp_left": [0.6, 0.7, 0.8], "mof_moe": [0.7, 0.9]}  # mof_moe:2 unfinished
    for name, per_seed in rates.items():
        for seed, rate in enumerate(per_seed):
            d = cell_dir(tmp_path, name, seed)
            d.mkdir(parents=True)
            (d / CELL_FILE).write_text(json.dumps({"variant": name, "seed": seed, "success_rate": rate,
                                                   "train_s": 1.0, "eval_s": 2.0}))  # fmt: skip
    # mof_moe seed 0 was evaluated on one checkpoint: two episodes whose chunks carry router weights
    rng = np.random.default_rng(0)
    episodes = []
    for duration, stamps in ((8.0, [0.0, 1.6, 3.2, 4.8, 6.4]), (5.0, [0.0, 1.6, 3.2])):
        late = rng.dirichlet(np.ones(4), size=len(stamps))
        episodes.append({"seed": len(episodes), "duration_s": duration, "chunk_stamps_s": stamps,
                         "router_late_weights_per_chunk": late.tolist(),
                         "expert_names": ["base_rel", "left", "right", "rel_traj"]})  # fmt: skip
    moe0 = cell_dir(tmp_path, "mof_moe", 0)
    (moe0 / "eval").mkdir()
    (moe0 / "eval" / "step_0000006.json").write_text(json.dumps({"per_episode": episodes}))
    cell = json.loads((moe0 / CELL_FILE).read_text())
    (moe0 / CELL_FILE).write_text(json.dumps({**cell, "per_checkpoint": [{"checkpoint": "step_0000006", "step": 6}]}))
    results = merge(tmp_path)
    router = results["router"]
    assert router["episodes"] == 2 and router["windows"] == 8 and router["expert_names"][1] == "left"
    # the amplitude, independently: chunks binned by stamp / duration (10 bins), each expert's mean
    # per filled bin, the std over those bins, the mean over the experts
    progress = np.concatenate([np.asarray(e["chunk_stamps_s"]) / e["duration_s"] for e in episodes])
    late = np.concatenate([np.asarray(e["router_late_weights_per_chunk"]) for e in episodes])
    bins = np.minimum((progress * 10).astype(int), 9)
    means = np.stack([late[bins == b].mean(axis=0) for b in np.unique(bins)])
    assert router["amplitude"] == pytest.approx(float(means.std(axis=0).mean()), rel=1e-9)
    assert router["advantage_over_oracle"] == pytest.approx(0.1) and Path(router["plot"]).is_file()
    left = results["variants"]["dp_left"]
    assert math.isclose(left["success_rate"], 0.7) and math.isclose(left["success_rate_sem"], 0.1 / math.sqrt(3))
    moe = results["variants"]["mof_moe"]
    assert moe["seeds"] == [0, 1] and math.isclose(moe["success_rate"], 0.8)
    assert math.isclose(moe["delta_to_oracle"], 0.1)
    # SE of mof_moe: sample std 0.1·√2 over 2 seeds, / √2 = 0.1
    assert math.isclose(moe["delta_to_oracle_sem"], math.hypot(0.1, 0.1 / math.sqrt(3)))
    assert results["oracle_frame"] == "dp_left" and results["missing_cells"] == ["mof_moe:2"]
    table = format_table(results)
    assert "| dp_left | 70.0 ± 5.8 | oracle | – | 3 |" in table and "| mof_moe | 80.0 ± 10.0 | +10.0 ± 11.5 | – | 2 |" in table
    assert "Worst frame: dp_base (-40.0 points" in table and "mof_moe:2" in table
    assert f"modulation amplitude {router['amplitude']:.4f}" in table
    assert [c["claim"] for c in results["claims"]] == ["Q1", "Q2"]  # no mof_ensemble, no ablation ran
    assert "- **Q1**, the action frame matters: oracle dp_left − worst dp_base: +40.0 ± 8.2 points: **holds**" in table
    assert "- **Q2**, mof_moe matches or beats the oracle frame (dp_left): +10.0 ± 11.5 points: **holds (within the errors)**" in table
    assert (tmp_path / "results.md").read_text().strip() == table and os.path.getsize(tmp_path / "results.png") > 1000


def test_one_seed_comparisons_carry_the_binomial_errors(tmp_path: Path) -> None:
    # one training seed each: the SE over seeds is 0, so the claims must use the episodes'
    # binomial SEs (a 15-point gap over 20 episodes each is not resolved; with SE 0 it "held")
    settings = ExperimentSettings(task="serving", variants=("dp_base", "dp_left", "mof_moe"), seeds=(0,), preset="tiny")
    (tmp_path / SETTINGS_FILE).write_text(json.dumps(settings.to_dict()))
    rates = {"dp_base": 0.55, "dp_left": 0.70, "mof_moe": 0.80}
    for name, p in rates.items():
        _finished_cell(tmp_path, name, 0, [i < round(20 * p) for i in range(20)])
    results = merge(tmp_path)
    se = {n: math.sqrt(p * (1 - p) / 20) for n, p in rates.items()}
    assert all(results["variants"][n]["episode_sem"] == pytest.approx(se[n]) for n in rates)
    q1, q2 = results["claims"]
    assert (q1["claim"], q2["claim"]) == ("Q1", "Q2")
    assert q1["delta"] == pytest.approx(0.15) and q1["delta_sem"] == pytest.approx(math.hypot(se["dp_left"], se["dp_base"]))
    assert q1["verdict"] == "not resolved" and not q1["holds"]
    assert q2["delta_sem"] == pytest.approx(math.hypot(se["mof_moe"], se["dp_left"])) and q2["verdict"] == "not resolved"
    table = format_table(results)
    assert "| mof_moe | 80.0 ± 8.9 (episodes, 1 seed) | +10.0 ± 13.6 (episodes) |" in table
    assert "oracle dp_left − worst dp_base: +15.0 ± 15.1 points: **not resolved**" in table, table


def _finished_cell(out: Path, name: str, seed: int, successes: list[bool]) -> None:
    """A finished cell of one checkpoint whose held-out episodes (EVAL_SEEDS order) had these outcomes."""
    d = cell_dir(out, name, seed)
    (d / "eval").mkdir(parents=True)
    episodes = [{"seed": EVAL_SEEDS[0] + i, "success": ok} for i, ok in enumerate(successes)]
    (d / "eval" / "step_0000006.json").write_text(json.dumps({"per_episode": episodes}))
    rate = sum(successes) / len(successes)
    (d / CELL_FILE).write_text(json.dumps({"variant": name, "seed": seed, "success_rate": rate, "train_s": 1.0,
                                           "eval_s": 1.0, "per_checkpoint": [{"checkpoint": "step_0000006", "step": 6}]}))  # fmt: skip


def test_seeds_that_agree_are_floored_at_the_episodes_error(tmp_path: Path) -> None:
    # three seeds at 19/20 each have an SE over seeds of 0; the error the table shows and the
    # comparisons carry is then the SE over the 20 held-out episodes they share: the binomial SE
    # over 20 when they fail the same episode, √3 smaller when each fails another; a variant whose
    # seeds spread more than its episodes keeps its SE over seeds
    variants = ("dp_base", "dp_left", "mof_moe", "mof_moe+no_aux")
    settings = ExperimentSettings(task="serving", variants=variants, seeds=(0, 1, 2), preset="tiny")
    (tmp_path / SETTINGS_FILE).write_text(json.dumps(settings.to_dict()))
    outcomes = {
        "dp_base": [[i < 11 for i in range(20)]] * 3,  # 55 %, the same episodes failed
        "dp_left": [[i < k for i in range(20)] for k in (10, 14, 18)],  # 50, 70, 90 %
        "mof_moe": [[i < 16 for i in range(20)]] * 3,  # 80 %
        "mof_moe+no_aux": [[i != s for i in range(20)] for s in range(3)],  # 95 %, a different failure each
    }
    for name, per_seed in outcomes.items():
        for seed, successes in enumerate(per_seed):
            _finished_cell(tmp_path, name, seed, successes)
    v = merge(tmp_path)["variants"]
    binomial20 = {n: math.sqrt(p * (1 - p) / 20) for n, p in {"dp_base": 0.55, "mof_moe": 0.8}.items()}
    for name in ("dp_base", "mof_moe"):
        assert v[name]["success_rate_sem"] == pytest.approx(0.0, abs=1e-12)
        assert comparison_sem(v[name]) == pytest.approx(binomial20[name]) and v[name]["episodes"] == 20
    # no_aux: q_e = 2/3 on three episodes, 1 on 17: √(3·(2/3 − 0.95)² + 17·0.05²) / 20
    no_aux = math.sqrt(3 * (2 / 3 - 0.95) ** 2 + 17 * 0.05**2) / 20
    assert v["mof_moe+no_aux"]["rollouts"] == 60 and comparison_sem(v["mof_moe+no_aux"]) == pytest.approx(no_aux)
    assert no_aux < math.sqrt(0.95 * 0.05 / 20) / math.sqrt(2)  # an independent failure per seed: smaller
    left_sem = 0.2 / math.sqrt(3)  # sample std 0.2 over 3 seeds, above its episodes' SE
    assert v["dp_left"]["episode_sem"] < left_sem and comparison_sem(v["dp_left"]) == pytest.approx(left_sem)
    assert v["mof_moe+no_aux"]["delta_to_base_sem"] == pytest.approx(math.hypot(no_aux, binomial20["mof_moe"]))
    results = json.loads((tmp_path / "results.json").read_text())
    q1 = results["claims"][0]  # dp_left − dp_base: 15 points against √(11.5² + 11.1²), not resolved
    assert q1["delta_sem"] == pytest.approx(math.hypot(left_sem, binomial20["dp_base"])) and q1["verdict"] == "not resolved"
    table = format_table(results)
    assert f"| mof_moe+no_aux | 95.0 ± {100 * no_aux:.1f} (episodes) |" in table
    assert "| dp_left | 70.0 ± 11.5 | oracle |" in table  # its own spread, not marked
    assert "vs mof_moe (episodes)" in table and "± 0.0" not in table


@pytest.mark.parametrize("rollouts", [1, 3, 20, 60, 1000])
def test_bound_limit_is_the_exact_clopper_pearson_bound_at_0_and_100_percent(rollouts: int) -> None:
    from scipy.stats import beta, binom

    upper, lower = bound_limit(0.0, rollouts), bound_limit(1.0, rollouts)
    assert upper is not None and lower is not None
    # Clopper–Pearson's one-sided bounds for 0 and for n successes of n: quantiles of Beta(1, n) and Beta(n, 1)
    assert upper == pytest.approx(beta.ppf(0.95, 1, rollouts), rel=1e-9)
    assert lower == pytest.approx(beta.ppf(0.05, rollouts, 1), rel=1e-9)
    # at the bound, n failures (n successes) in a row have probability 5 %
    assert binom.pmf(0, rollouts, upper) == pytest.approx(0.05) and binom.pmf(rollouts, rollouts, lower) == pytest.approx(0.05)
    assert upper == pytest.approx(1.0 - lower)  # the two are mirror images
    assert bound_limit(0.0, rollouts, confidence=0.99) > upper  # more confidence, a wider bound  # type: ignore[operator]
    if rollouts >= 20:
        assert upper == pytest.approx(3.0 / rollouts, rel=0.17)  # the rule of three


def test_bound_limit_is_none_in_between_and_refuses_bad_arguments() -> None:
    assert bound_limit(0.05, 20) is None and bound_limit(0.5, 60) is None
    with pytest.raises(ValueError, match="at least one rollout"):
        bound_limit(0.0, 0)
    with pytest.raises(ValueError, match="confidence"):
        bound_limit(0.0, 20, confidence=1.0)


def test_the_table_gives_rates_at_0_and_100_percent_their_exact_bound(tmp_path: Path) -> None:
    settings = ExperimentSettings(task="serving", variants=("dp_base", "dp_left", "mof_moe"), seeds=(0, 1, 2), preset="tiny")
    (tmp_path / SETTINGS_FILE).write_text(json.dumps(settings.to_dict()))
    outcomes = {"dp_base": [False] * 20, "dp_left": [True] * 20, "mof_moe": [i < 10 for i in range(20)]}
    for name, successes in outcomes.items():
        for seed in range(3):
            _finished_cell(tmp_path, name, seed, successes)
    table = format_table(merge(tmp_path))
    # 0 of 60 rollouts: p ≤ 1 − 0.05^(1/60) = 4.9 %; 60 of 60: p ≥ 95.1 %; 50 %: no bound
    assert "| dp_base | 0.0 ± 0.0 (≤ 4.9, 95 %) |" in table, table
    assert "| dp_left | 100.0 ± 0.0 (≥ 95.1, 95 %) |" in table
    assert "| mof_moe | 50.0 ± 11.2 (episodes) |" in table
    assert "exact one-sided 95 % bound" in table


def test_settings_refuse_what_cannot_run() -> None:
    good = {"task": "lift_tray", "variants": ("dp_left",), "preset": "tiny"}
    # train() saves every checkpoint_every steps and at the end: 7 steps every 5 save steps 5 and 7
    ExperimentSettings(**good, steps=7, checkpoint_every=5, last_k=2)
    with pytest.raises(ValueError, match="save only 2"):
        ExperimentSettings(**good, steps=7, checkpoint_every=5, last_k=3)
    with pytest.raises(ValueError, match=r"train\.steps is a setting"):
        ExperimentSettings(**good, overrides=("train.steps=5",))
    with pytest.raises(ValueError, match="variant 'dp_torso'"):
        ExperimentSettings(**{**good, "variants": ("dp_torso",)})
    with pytest.raises(ValueError, match="held-out"):
        ExperimentSettings(**good, first_eval_seed=5)
    with pytest.raises(ValueError, match="unknown task"):
        ExperimentSettings(**{**good, "task": "juggling"})
    with pytest.raises(ValueError, match="distinct"):
        ExperimentSettings(**good, seeds=(0, 0))
    assert parse_cell("mof_ensemble+ortho_proj:2") == ("mof_ensemble+ortho_proj", 2)
    with pytest.raises(ValueError, match="VARIANT:SEED"):
        parse_cell("mof_moe")
