"""`mof bench controller` options take effect (no timing is asserted): ``--threads`` sets the
thread count OpenBLAS itself reports, the collector stays out of the timed cycles, and
``--realtime`` either runs under SCHED_FIFO or says why not, ``--paced`` keeps the controller's
period and ``--assembly`` picks the cycle's arithmetic. And `OutOfLoopCollector` holds
automatic collections back until `after_cycle`, which frees the cycles."""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
import time
import weakref

import numpy as np
import pytest

from mof_core.bench.controller import ConstantWork, slow_window_correlation
from mof_core.control import native_cycle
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


def test_paced_runs_each_cycle_on_the_controllers_period_and_assembly_picks_the_arithmetic() -> None:
    start = time.monotonic()
    paced = _bench("--paced", "--repeats", "1", "--no-reference", "--assembly", "numpy")
    # 40 cycles on a 10 ms schedule cannot take less than 0.4 s (a sleep never returns early)
    assert time.monotonic() - start >= 40 * 0.01
    assert paced["paced"] is True and paced["period_s"] == 0.01 and paced["modes"] == {"tracking": 40}
    assert paced["qp_assembly"] == "numpy" and paced["qp_assembly_note"] == "requested"
    plain = _bench("--repeats", "1", "--no-reference")
    assert plain["paced"] is False and plain["period_s"] == 0.0
    assert plain["qp_assembly"] == ("c" if native_cycle.library() is not None else "numpy")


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


def test_probe_reports_per_run_its_tail_and_the_slow_window_correlation() -> None:
    result = _bench("--cycles", "400", "--repeats", "2", "--no-reference", "--probe-us", "20")
    probe = result["probe"]
    assert isinstance(probe, dict) and probe["units"] >= 1 and probe["p99_over_median"] >= 1.0
    runs = result["runs"]
    assert isinstance(runs, list) and len(runs) == 2
    for r in runs:
        assert r["probe_p99_over_median"] >= 1.0
        assert r["slow_window_correlation"] is None or -1.0 <= r["slow_window_correlation"] <= 1.0
    assert "probe" not in _bench("--repeats", "1", "--no-reference")  # off by default
    with pytest.raises(AssertionError, match="probe-us"):
        _bench("--probe-us", "-1")


def _phases(rng: np.random.Generator, slow_windows: list[int], n: int = 2000, window: int = 100) -> np.ndarray:
    """Samples near 100 µs with machine noise, at half speed in the given windows."""
    x = 100e-6 * (1.0 + 0.05 * rng.random(n))
    for w in slow_windows:
        x[w * window:(w + 1) * window] *= 2.0
    return x


def test_slow_window_correlation_tells_shared_slow_stretches_from_the_cycles_own() -> None:
    rng = np.random.default_rng(0)
    # the machine slow in windows 3, 4 and 11: both series slow there
    assert slow_window_correlation(_phases(rng, [3, 4, 11]), _phases(rng, [3, 4, 11])) == pytest.approx(1.0)
    # the cycle slow where the probe was not: its own slowness
    assert slow_window_correlation(_phases(rng, [3, 4, 11]), _phases(rng, [7, 15])) < 0.0
    # partly shared, with single slow cycles scattered (a probe hit by an interrupt)
    cycle, probe = _phases(rng, [2, 9]), _phases(rng, [2])
    probe[rng.choice(2000, 20, replace=False)] *= 3.0
    assert 0.3 < slow_window_correlation(cycle, probe) < 0.95  # type: ignore[operator]
    # nothing slow anywhere: nothing to correlate
    assert slow_window_correlation(_phases(rng, []), _phases(rng, [5])) is None
    with pytest.raises(ValueError, match="equal 1-D"):
        slow_window_correlation(np.ones(300), np.ones(200))
    with pytest.raises(ValueError, match="two windows"):
        slow_window_correlation(np.ones(150), np.ones(150))


def test_constant_work_calibrates_to_its_target() -> None:
    work = ConstantWork()
    assert work.unit() == work.unit()  # the same work, the same result
    few, many = work.calibrate(1e-6), work.calibrate(1e-3)
    assert few >= 1 and many > 10 * few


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
