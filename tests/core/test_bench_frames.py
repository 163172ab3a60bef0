"""Smoke test of `mof bench frames` (no timing is asserted: tests never time things)."""

from __future__ import annotations

import argparse
import json

import torch

from mof_core.bench import frames as bench

torch.set_num_threads(1)


def test_bench_frames_reports_every_figure(capsys) -> None:  # type: ignore[no-untyped-def]
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(["--json", "--repeats", "2", "--unet-repeats", "1", "--layout", "23d", "--horizon", "8"])
    assert bench.run(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["layout"] == "23d" and out["horizon"] == 8 and out["experts"] == ["base_rel", "left", "right", "rel_traj"]
    for key in ("per_step_normalized_us", "per_step_planned_us", "per_step_raw_us", "unet_forward_us"):
        assert out[key] > 0
    assert out["unet_params"] > 10_000_000  # the paper configuration, not a toy denoiser
    # what is timed is the frame change: the planned path equals the direct one and each expert's
    # state goes back to the canonical chunk (a plan that skipped the inverse, or a timed function
    # that did not transform, fails here)
    assert out["planned_vs_normalized_max_abs"] < 1e-5
    assert out["round_trip_max_abs"] < 1e-4
