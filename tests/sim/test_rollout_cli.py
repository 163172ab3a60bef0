"""`mof rollout` and `mof eval --closed-loop`: closed-loop evaluation on held-out seeds, JSON with
the success rate and its standard error, per-episode guard and wrist-force figures."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from mof_core.cli import main
from mof_core.train.checkpoint import TrainState, save_checkpoint
from mof_core.train.config import RunConfig
from mof_core.train.eval_cli import aggregate, last_checkpoints
from sim_bridge.rollout_cli import summarize
from sim_bridge.tasks import EVAL_SEEDS


def _last_json(capsys) -> dict:  # type: ignore[no-untyped-def]
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_scripted_rollout_in_two_workers(capsys) -> None:  # type: ignore[no-untyped-def]
    code = main(["rollout", "--policy", "scripted", "--task", "lift_tray", "--episodes", "2", "--workers", "2",
                 "--zero-latency", "--json"])  # fmt: skip
    assert code == 0
    out = _last_json(capsys)
    assert out["episodes"] == 2 and out["successes"] == 2 and out["success_rate"] == 1.0
    assert out["success_rate_se"] == 0.0 and out["guard_latches"] == 0
    assert [e["seed"] for e in out["per_episode"]] == [EVAL_SEEDS.start, EVAL_SEEDS.start + 1]
    for episode in out["per_episode"]:
        assert {"seed", "success", "guard_latched", "peak_wrist_force_n", "base_travel_m", "chunks"} <= set(episode)
        assert episode["success"] and not episode["guard_latched"] and episode["peak_wrist_force_n"] < 60.0
    assert out["peak_wrist_force_n"] == max(e["peak_wrist_force_n"] for e in out["per_episode"])
    assert out["real_time_factor"] > 0


def test_rollout_fixed_latency_is_the_latency_of_every_chunk(capsys) -> None:  # type: ignore[no-untyped-def]
    code = main(["rollout", "--policy", "scripted", "--task", "lift_tray", "--episodes", "1", "--latency", "0.3",
                 "--episode-time", "2.0", "--json"])  # fmt: skip
    assert code == 0
    out = _last_json(capsys)
    assert out["spec"]["fixed_latency_s"] == 0.3
    assert out["per_episode"][0]["chunks"] >= 1 and out["per_episode"][0]["mean_latency_s"] == 0.3
    for bad in (["--latency", "-0.1"], ["--latency", "0.2", "--zero-latency"]):
        assert main(["rollout", "--policy", "scripted", "--task", "lift_tray", "--episodes", "1", *bad]) == 2
        assert "--latency" in capsys.readouterr().err


def test_rollout_transport_delays_and_controller_overrides(capsys) -> None:  # type: ignore[no-untyped-def]
    args = ["rollout", "--policy", "scripted", "--task", "lift_tray", "--episodes", "1", "--episode-time", "1.0"]
    assert main([*args, "--state-delay", "0.05", "--command-delay", "0.02", "--controller-set", "ik.ee_gain=0.1",
                 "--json"]) == 0  # fmt: skip
    out = _last_json(capsys)
    assert (out["spec"]["state_delay_s"], out["spec"]["command_delay_s"]) == (0.05, 0.02)
    assert out["spec"]["controller_overrides"] == ["ik.ee_gain=0.1"]
    for bad, says in ((["--controller-set", "ik.nope=1"], "ik.nope"), (["--state-delay", "-0.1"], "--state-delay"),
                      (["--command-delay", "2"], "--command-delay")):  # fmt: skip
        assert main([*args, *bad]) == 2
        assert says in capsys.readouterr().err


def test_rollout_refuses_training_seeds_and_ambiguous_policies(capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["rollout", "--policy", "scripted", "--task", "lift_tray", "--episodes", "2", "--seed", "5"]) == 2
    assert "held-out" in capsys.readouterr().err
    assert main(["rollout", "--task", "lift_tray", "--episodes", "1"]) == 2
    assert "checkpoint" in capsys.readouterr().err
    assert main(["rollout", "some/ckpt", "--policy", "scripted", "--task", "lift_tray", "--episodes", "1"]) == 2
    assert "not both" in capsys.readouterr().err


def test_summary_statistics() -> None:
    episodes = [{"success": s, "guard_latched": g, "peak_wrist_force_n": f, "duration_s": 10.0, "wall_s": 2.0,
                 "mean_latency_s": 0.01} for s, g, f in [(True, False, 5.0), (False, True, 130.0), (True, False, 7.0),
                                                          (True, False, 3.0)]]  # fmt: skip
    out = summarize(episodes)
    assert out["successes"] == 3 and out["success_rate"] == 0.75
    assert math.isclose(out["success_rate_se"], math.sqrt(0.75 * 0.25 / 4))
    assert out["guard_latches"] == 1 and out["peak_wrist_force_n"] == 130.0 and out["real_time_factor"] == 5.0
    rows = [{"success_rate": 0.5, "successes": 5, "episodes": 10}, {"success_rate": 0.7, "successes": 7, "episodes": 10},
            {"success_rate": 0.9, "successes": 9, "episodes": 10}]  # fmt: skip
    total = aggregate(rows)
    assert math.isclose(total["mean_success_rate"], 0.7) and math.isclose(total["se_across_checkpoints"], 0.2 / math.sqrt(3))
    assert math.isclose(total["pooled_success_rate"], 0.7) and math.isclose(total["pooled_se"], math.sqrt(0.21 / 30))


def _tiny_run(run_dir: Path, steps: list[int], perturb: bool = False) -> None:
    from mof_core.bench.policy import _perturb_
    from mof_core.normalizer import FrameNormalizer
    from mof_core.policy import build_policy, preset

    torch.manual_seed(0)
    config = preset("tiny")
    policy = build_policy(config)
    if perturb:  # the router head off its zero initialisation: weights that depend on the input
        _perturb_(policy, 0)
    rng = np.random.default_rng(0)
    layout = config.action_layout
    policy.set_normalizer(FrameNormalizer.fit(layout, {f: rng.uniform(-0.5, 0.5, (64, layout.dim)) for f in config.frames_needed}))
    for step in steps:
        save_checkpoint(run_dir / "checkpoints" / f"step_{step:07d}", policy, RunConfig(policy=policy.config.to_dict()),
                        policy.normalizer, None, TrainState(step=step))  # fmt: skip


def test_rollout_router_report_is_the_modulation_of_the_late_phase_weights(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    run_dir = tmp_path / "run"
    _tiny_run(run_dir, [5], perturb=True)
    out_dir = tmp_path / "router"
    code = main(["rollout", str(run_dir / "checkpoints" / "step_0000005"), "--task", "lift_tray", "--episodes", "2",
                 "--episode-time", "3.5", "--zero-latency", "--router-report", str(out_dir), "--json"])  # fmt: skip
    assert code == 0
    out = _last_json(capsys)
    router = out["router"]
    assert router["episodes"] == 2 and Path(router["plot"]).is_file() and Path(router["plot"]).parent == out_dir
    # the amplitude, computed here from the per-episode JSON: chunks binned by stamp / duration
    # into 10 bins, each expert's mean per filled bin, std over the bins, mean over the experts
    progress = np.concatenate([np.asarray(e["chunk_stamps_s"]) / e["duration_s"] for e in out["per_episode"]])
    late = np.concatenate([np.asarray(e["router_late_weights_per_chunk"]) for e in out["per_episode"]])
    assert late.shape == (router["windows"], len(router["expert_names"])) and router["windows"] >= 4
    np.testing.assert_allclose(late.sum(axis=1), 1.0, atol=1e-5)
    bins = np.minimum((progress * 10).astype(int), 9)
    means = np.stack([late[bins == b].mean(axis=0) for b in np.unique(bins)])
    assert router["amplitude"] == pytest.approx(float(means.std(axis=0).mean()), abs=1e-6)
    assert router["amplitude"] > 0  # the tiny policy's router sees the denoising state: not constant
    assert main(["rollout", "--policy", "scripted", "--task", "lift_tray", "--episodes", "1", "--router-report",
                 str(out_dir)]) == 2  # fmt: skip
    assert "router" in capsys.readouterr().err


def test_eval_closed_loop_runs_the_last_checkpoints_on_the_same_seeds(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    run_dir = tmp_path / "run"
    _tiny_run(run_dir, [5, 20, 10])
    assert [p.name for p in last_checkpoints(run_dir, 2)] == ["step_0000010", "step_0000020"]
    report = tmp_path / "table.md"
    code = main(["eval", "--closed-loop", str(run_dir), "--task", "lift_tray", "--last-k", "2", "--episodes", "1",
                 "--episode-time", "1.0", "--zero-latency", "--report", str(report), "--json"])  # fmt: skip
    assert code == 0
    out = _last_json(capsys)
    assert [r["step"] for r in out["per_checkpoint"]] == [10, 20] and out["checkpoints"] == 2
    assert out["seeds"] == [EVAL_SEEDS.start] and out["episodes"] == 2
    for row in out["per_checkpoint"]:
        assert [e["seed"] for e in row["per_episode"]] == out["seeds"]
        assert row["per_episode"][0]["chunks"] == 1  # 1 s of sim time: the first chunk only
    table = report.read_text().strip().splitlines()
    assert table == out["table"].splitlines() and len(table) == 2 + 2 + 2
    assert main(["eval", "--closed-loop", str(tmp_path), "--task", "lift_tray"]) == 2
    assert "no checkpoints" in capsys.readouterr().err
    assert main(["eval", "--closed-loop", str(run_dir), "--task", "lift_tray", "--seeds", "3"]) == 2
    assert "held-out" in capsys.readouterr().err
