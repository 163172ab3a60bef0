"""A small, fast Fig. 1 acceptance: after the same steps, DP in the left EE frame has a much lower
action error than DP in the base frame on the synthetic left-frame task.

The full experiment (all five variants, more steps) is `python -m mof_core.experiments.fig1`;
its numbers are in docs/training.md.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mof_core.experiments.fig1 import Fig1Settings, format_table, run_experiment


def test_left_frame_policy_beats_base_frame_policy(tmp_path: Path) -> None:
    settings = Fig1Settings(preset="tiny", steps=150, batch_size=32, lr=1e-3, warmup_steps=20, seed=0,
                            n_episodes=20, val_episodes=4, episode_length=30, eval_windows=48,
                            variants=("dp_base", "dp_left", "dp_left@scale_of_base_rel"))
    results = run_experiment(settings, tmp_path, progress=False)
    base = results["variants"]["dp_base"]["position_error_m"]
    left = results["variants"]["dp_left"]["position_error_m"]
    print(format_table(results))
    assert left < 0.6 * base, (left, base)
    assert results["acceptance"]["left_beats_base"]
    # what the experiment leaves behind
    saved = json.loads((tmp_path / "results.json").read_text())
    assert set(saved["variants"]) == {"dp_base", "dp_left", "dp_left@scale_of_base_rel"}
    assert (tmp_path / "fig1.png").stat().st_size > 1000
    assert Path(saved["variants"]["dp_left"]["checkpoint"], "config.json").exists()
    # the diagnostic variant: the left-frame DP with the base_rel frame's (wider) position scale,
    # saved with its checkpoint
    from mof_core.train.checkpoint import load_policy

    own, wide = (saved["variants"][v]["position_scale_m"] for v in ("dp_left", "dp_left@scale_of_base_rel"))
    assert wide > 1.5 * own
    reloaded = load_policy(saved["variants"]["dp_left@scale_of_base_rel"]["checkpoint"], "cpu")
    assert reloaded.normalizer.position_scale == {"left": wide}


def test_acceptance_checks_and_merge(tmp_path: Path) -> None:
    from mof_core.experiments.fig1 import DEFAULT_VARIANTS, acceptance, merge_results, mof_variant

    settings = Fig1Settings()
    # the MoF variants the checks read are those with the settings' canonical frame (left)
    assert mof_variant(settings, "mof_moe") == "mof_moe+canonical_left" and "mof_moe+canonical_left" in DEFAULT_VARIANTS
    assert mof_variant(Fig1Settings(mof_canonical="base_rel"), "mof_moe") == "mof_moe"
    ens = "mof_ensemble+canonical_left"
    good = {"dp_base": 0.8, "dp_left": 0.1, "mof_moe+canonical_left": 0.105, ens: 0.09, f"{ens}+ortho_proj": 0.5,
            "mof_moe": 0.3}  # another canonical: reported, not checked

    def table(pos: dict[str, float]) -> dict[str, dict[str, float]]:
        # rotation error follows the position error here (the ortho check reads rotations)
        return {k: {"position_error_m": v, "rotation_error_rad": 2 * v} for k, v in pos.items()}

    res = acceptance(table(good), settings)
    assert res == {"left_beats_base": True, "mof_moe_at_least_best_single": True,
                   "mof_ensemble_at_least_best_single": True, "ortho_proj_hurts_ensemble": True, "all": True}
    bad = {**good, "mof_moe+canonical_left": 0.2, f"{ens}+ortho_proj": 0.1}
    res = acceptance(table(bad), settings)
    assert not res["mof_moe_at_least_best_single"] and not res["ortho_proj_hurts_ensemble"] and not res["all"]
    # "at least as good" holds on both errors: a better position does not excuse a worse rotation
    worse_rotation = table(good)
    worse_rotation[ens]["rotation_error_rad"] = 3 * worse_rotation["dp_left"]["rotation_error_rad"]
    assert not acceptance(worse_rotation, settings)["mof_ensemble_at_least_best_single"]
    with pytest.raises(ValueError, match="mof_canonical"):
        Fig1Settings(mof_canonical="head")
    with pytest.raises(ValueError, match="scale_of"):
        Fig1Settings(variants=("dp_left@scale_of_torso",))
    assert acceptance({}, settings)["all"] is False  # nothing checked is not a pass
    for name, variants in (("a", ("dp_base", "dp_left")), ("b", (ens,))):
        d = tmp_path / name
        d.mkdir()
        r = {"settings": {**settings.__dict__, "variants": list(variants)},
             "variants": {v: {"position_error_m": good[v], "rotation_error_rad": 0.1, "train_s": 1} for v in variants}}
        (d / "results.json").write_text(json.dumps(r))
    merged = merge_results([tmp_path / "a", tmp_path / "b"], settings)
    assert list(merged["variants"]) == ["dp_base", "dp_left", ens]
    assert merged["acceptance"]["mof_ensemble_at_least_best_single"] and "ortho_proj_hurts_ensemble" not in merged["acceptance"]
    other = json.loads((tmp_path / "b" / "results.json").read_text())
    other["settings"]["steps"] = 7
    (tmp_path / "b" / "results.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="settings differ"):
        merge_results([tmp_path / "a", tmp_path / "b"], settings)


def test_aggregate_seeds_means_standard_errors_and_refusals(tmp_path: Path) -> None:
    from mof_core.experiments.fig1 import aggregate_seeds

    settings = Fig1Settings()
    values = {  # variant: per-seed position errors (rotation = 2 × position)
        "dp_base": [0.8, 0.7, 0.9], "dp_left": [0.10, 0.12, 0.08], "mof_moe+canonical_left": [0.09, 0.1, 0.11],
    }
    dirs = []
    for seed in range(3):
        d = tmp_path / f"seed_{seed}"
        d.mkdir()
        r = {"settings": {**settings.__dict__, "seed": seed, "variants": list(values)},
             "variants": {v: {"position_error_m": p[seed], "rotation_error_rad": 2 * p[seed], "train_s": 10 + seed}
                          for v, p in values.items()}}
        if seed == 2:  # a variant only one run has is left out
            r["variants"]["dp_right"] = {"position_error_m": 1.0, "rotation_error_rad": 1.0, "train_s": 1}
        (d / "results.json").write_text(json.dumps(r))
        dirs.append(d)
    agg = aggregate_seeds(dirs, settings)
    assert list(agg["variants"]) == list(values) and agg["settings"]["seeds"] == [0, 1, 2]
    left = agg["variants"]["dp_left"]
    assert left["position_error_m"] == pytest.approx(0.10)
    assert left["position_error_sem"] == pytest.approx(0.02 / 3**0.5)  # sample std 0.02, n = 3
    assert left["rotation_error_sem"] == pytest.approx(0.04 / 3**0.5)
    assert left["per_seed"]["1"] == {"position_error_m": 0.12, "rotation_error_rad": 0.24}
    assert agg["acceptance"]["left_beats_base"] and agg["acceptance"]["mof_moe_at_least_best_single"]
    assert "seed" not in agg["settings"] and agg["variants"]["dp_base"]["train_s"] == pytest.approx(11)
    assert "±" in format_table(agg)
    with pytest.raises(ValueError, match="same seed"):
        aggregate_seeds([dirs[0], dirs[0]], settings)
    other = json.loads((dirs[1] / "results.json").read_text())
    other["settings"]["steps"] = 7
    (dirs[1] / "results.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="more than the seed"):
        aggregate_seeds(dirs, settings)
