"""`mof bench controller` options take effect (no timing is asserted): ``--threads`` sets the
thread count OpenBLAS itself reports, the collector stays out of the timed cycles, and
``--realtime`` either runs under SCHED_FIFO or says why not. And `OutOfLoopCollector` holds
automatic collections back until `after_cycle`, which frees the cycles."""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
import weakref

import pytest

from mof_core.control.gc_policy import OutOfLoopCollector


def _bench(*args: str) -> dict[str, object]:
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    proc = subprocess.run(
        [sys.executable, "-m", "mof_core.cli", "bench", "controller", "--json", "--cycles", "40", "--warmup", "0", *args],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.mark.parametrize("threads", [1, 2])
def test_threads_sets_openblas_at_run_time(threads: int) -> None:
    result = _bench("--threads", str(threads))
    assert result["blas_threads"] == threads
    assert result["gc"] == "outside" and result["gc_collections_in_cycles"] == 0
    assert result["modes"] == {"tracking": 40}


def test_repeats_report_each_run_the_per_cycle_minimum_and_a_constant_work_reference() -> None:
    result = _bench("--repeats", "3")
    runs = result["runs"]
    assert isinstance(runs, list) and len(runs) == 3 and result["repeats"] == 3
    assert runs[0]["median_us"] == result["cycle"]["median_us"]  # type: ignore[index]  # the first run keeps the old fields
    fastest = result["cycle_min_over_repeats"]
    assert isinstance(fastest, dict)
    # the per-cycle minimum over the runs is at most every run, percentile by percentile
    for key in ("median_us", "p99_us"):
        assert fastest[key] <= min(r[key] for r in runs) + 0.1
    assert -1.0 <= float(result["repeat_correlation"]) <= 1.0  # type: ignore[arg-type]
    ref = result["reference_workload"]
    assert isinstance(ref, dict) and ref["units"] >= 1 and ref["median_us"] > 0 and ref["p99_over_median"] >= 1.0
    assert all(r["p99_over_median"] >= 1.0 for r in runs)
    assert result["meets_tail"] == all(r["p99_us"] <= 500.0 and r["p99_over_median"] <= 2.0 for r in runs)
    single = _bench("--repeats", "1", "--no-reference")
    assert len(single["runs"]) == 1 and "cycle_min_over_repeats" not in single and "reference_workload" not in single  # type: ignore[arg-type]


def test_realtime_runs_or_says_why() -> None:
    result = _bench("--realtime")
    assert result["realtime_requested"] is True
    assert result["realtime"] is True or "SCHED_FIFO not permitted" in str(result["realtime_error"])


class _Cycle:
    def __init__(self) -> None:
        self.me = self


def test_out_of_loop_collector_defers_collection_to_after_cycle() -> None:
    starts: list[int] = []

    def on_gc(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            starts.append(info["generation"])

    collector = OutOfLoopCollector((100, 10, 10))
    gc.callbacks.append(on_gc)
    try:
        with collector:
            starts.clear()
            probe = _Cycle()
            alive = weakref.ref(probe)
            del probe
            for _ in range(1000):  # ten times the threshold of cyclic garbage
                _Cycle()
            assert starts == []  # no automatic collection inside the "cycle"
            assert alive() is not None  # the cycle is garbage, not yet collected
            assert collector.after_cycle() >= 0
            assert alive() is None and starts
            assert collector.after_cycle() == -1  # nothing new to collect
        assert gc.isenabled()
    finally:
        gc.callbacks.remove(on_gc)
        gc.unfreeze()
