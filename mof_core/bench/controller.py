"""`mof bench controller [--json]`: latency of the full 100 Hz whole-body control cycle.

One cycle is `WholeBodyController.step(now)`: guard and input checks, the scheduler's
interpolation, the 1 Hz low-pass, the admittance, Pinocchio kinematics, the QP assembly and the
daqp solve, the differential drive and the head. It runs against a kinematic RB-Y1 (the commanded
velocities integrated exactly, not timed) whose two hands follow moving targets: circles of
5 cm radius in front of the home pose, sent as 16-step chunks at 5 Hz and replanned every 1.6 s as
the simulation policy does. The chunk submission (5 Hz, in the subscription callback) and the
sensor inputs are timed separately. The budget is p99 ≤ 0.5 ms per cycle of wall-clock time.

Wall-clock percentiles include the time the OS gave the CPU to other processes; on a loaded
shared machine they measure the neighbours. The JSON therefore also reports the cycle's own CPU
time (CLOCK_THREAD_CPUTIME_ID) and the load average, and ``--realtime`` runs the loop under
SCHED_FIFO (as a robot's control process would run) so that only the code is measured; without
the privilege the run goes on at normal priority and the JSON says why (``realtime_error``).

The loop runs as controller_node runs it: Python's garbage collector kept out of the cycle
(`mof_core.control.gc_policy.OutOfLoopCollector`, its collections timed separately as
``gc_after_cycle``; ``--gc auto`` leaves CPython's automatic collector on, for comparison), and
BLAS limited to ``--threads`` threads through the loaded OpenBLAS itself (numpy is imported
before this module runs, so setting OPENBLAS_NUM_THREADS here would change nothing; the JSON
reports the count OpenBLAS reads back).

Which stretches were the machine's: ``--probe-us 50`` runs about 50 µs of constant work right
after every cycle (outside the cycle's timing) and reports, per run, the probe's own p99 / median
and `slow_window_correlation`: over windows of 100 cycles, the correlation between the fraction of
slow cycles and the fraction of slow probes. A run whose tail comes from stretches where constant
work slowed down as much has a correlation near 1; a tail of the cycle's own has none.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
import platform
import sys
import time
from typing import cast

import numpy as np

from mof_core.control.ik_qp import ASSEMBLIES
from mof_core.control.realtime import leave_realtime, request_realtime

#: p99 budget of one cycle (s), from the issue.
BUDGET_P99_S = 0.5e-3
#: the SCHED_FIFO priority of ``--realtime`` (controller_node's ``realtime_priority``)
BENCH_PRIORITY = 10


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--cycles", type=int, default=10000, help="timed control cycles (>= 10000 for the budget)")
    parser.add_argument("--warmup", type=int, default=200, help="untimed cycles first")
    parser.add_argument("--replan-period", type=float, default=1.6, help="seconds between chunks")
    parser.add_argument("--radius", type=float, default=0.05, help="radius of the hands' circles (m)")
    parser.add_argument("--period", type=float, default=4.0, help="period of the hands' circles (s)")
    parser.add_argument("--threads", type=int, default=1, help="BLAS threads (numpy's OpenBLAS, set at run time)")
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="run the loop under SCHED_FIFO priority 10 (as a robot's control process); without the privilege, "
        "runs at normal priority and says so",
    )
    parser.add_argument("--repeats", type=int, default=3,
                        help="runs of the same deterministic cycles (the per-cycle minimum over them is the code's own time)")
    parser.add_argument("--no-reference", action="store_true", help="skip the constant-work reference loop")
    parser.add_argument(
        "--probe-us",
        type=float,
        default=0.0,
        help="after every cycle (untimed in the cycle), constant work of about this many µs, timed on its own: "
        "whether the machine was slow in the same stretches as the cycle (0: off)",
    )
    parser.add_argument(
        "--paced",
        action="store_true",
        help="run the cycles at the controller's rate (100 Hz: sleep to the next tick after each, as "
        "controller_node's timer does; the cycles then find their caches cold) instead of back to back; "
        "takes cycles / rate seconds per run",
    )
    parser.add_argument(
        "--assembly",
        choices=ASSEMBLIES,
        default="auto",
        help="who builds the IK's QP each cycle: auto (C where it compiles, as controller_node), c, or numpy "
        "(the reference assembly, for comparison)",
    )
    parser.add_argument(
        "--gc",
        choices=("outside", "auto"),
        default="outside",
        help="outside: the garbage collector runs between cycles, as in controller_node (default); auto: CPython's",
    )


#: Exported setters of the OpenBLAS builds numpy ships (scipy-openblas, 64-bit ints) or links.
_OPENBLAS_SYMBOLS = (
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
)


def set_blas_threads(n: int) -> int | None:
    """Set the thread count of every OpenBLAS this process has loaded; returns the count the
    library reads back (None: no OpenBLAS found, e.g. another BLAS or not Linux).

    Environment variables are read once when OpenBLAS loads, i.e. when numpy is imported, which
    happens before any subcommand runs: only the library's own setter works at this point.
    """
    if n < 1:
        raise ValueError(f"BLAS threads must be >= 1, got {n}")
    try:
        with open("/proc/self/maps") as maps:
            paths = sorted({line.split()[-1] for line in maps if "openblas" in line.lower() and "/" in line})
    except OSError:
        return None
    result: int | None = None
    for path in paths:
        lib = ctypes.CDLL(path)
        for setter, getter in _OPENBLAS_SYMBOLS:
            if hasattr(lib, setter) and hasattr(lib, getter):
                getattr(lib, setter)(ctypes.c_int(n))
                result = int(getattr(lib, getter)())
                break
    return result


def _stats(samples: np.ndarray) -> dict[str, float]:
    us = samples * 1e6
    return {
        "median_us": round(float(np.median(us)), 1),
        "mean_us": round(float(us.mean()), 1),
        "p90_us": round(float(np.percentile(us, 90)), 1),
        "p99_us": round(float(np.percentile(us, 99)), 1),
        "p999_us": round(float(np.percentile(us, 99.9)), 1),
        "max_us": round(float(us.max()), 1),
    }


def run_benchmark(
    cycles: int = 10000,
    warmup: int = 200,
    replan_period: float = 1.6,
    radius: float = 0.05,
    period: float = 4.0,
    progress: bool = True,
    pause_every: int = 0,
    collector: str = "outside",
    keep_samples: bool = False,
    probe_units: int = 0,
    assembly: str = "auto",
    paced: bool = False,
) -> dict[str, object]:
    """Run the benchmark; ``pause_every`` > 0 sleeps 1 ms (untimed) after that many cycles, which
    keeps a SCHED_FIFO loop under the kernel's real-time throttling (95 % of each second).
    ``collector``: "outside" (gc between cycles, untimed in ``cycle``, timed as ``gc_after_cycle``)
    or "auto" (CPython's automatic collection, wherever it lands). ``keep_samples``: the timed
    cycles' wall-clock seconds under ``"cycle_samples_s"`` (an array, not JSON). ``probe_units`` > 0:
    that many `ConstantWork` units after every cycle (outside the cycle's timing), their statistics
    under ``"probe"`` and their agreement with the cycle's slow stretches under
    ``"slow_window_correlation"``. ``paced``: each cycle starts on the controller's own period
    (sleeping to the next tick after the untimed work, a late cycle restarting the schedule), as
    controller_node's timer runs it, instead of right after the previous one. ``assembly``: the
    `WholeBodyController`'s (C or numpy cycle arithmetic)."""
    import pinocchio as pin
    from tqdm import tqdm

    from mof_core import robot_model as rm
    from mof_core.action_space import ActionLayout
    from mof_core.control.chunk import ActionChunkData
    from mof_core.control.controller import TRACKING, WholeBodyController
    from mof_core.control.gc_policy import OutOfLoopCollector

    controller = WholeBodyController(assembly=assembly)
    model = controller.model
    cfg = controller.config
    dt = cfg.dt
    names = rm.ACTUATED_JOINTS + rm.WHEEL_JOINTS
    joints = np.array([rm.HOME_POSITIONS.get(n, 0.0) for n in names])
    n_act = len(rm.ACTUATED_JOINTS)
    base = np.eye(4)
    # Home tool-centre poses in the base frame.
    data = model.createData()
    q = pin.neutral(model)
    for name, value in zip(names, joints):
        q[model.joints[model.getJointId(name)].idx_q] = value
    pin.framesForwardKinematics(model, data, q)
    home = [data.oMf[model.getFrameId(f"{side}_ee")].homogeneous.copy() for side in ("left", "right")]
    layout = ActionLayout.bimanual()
    horizon, action_dt = 16, 0.2

    def circle(t: float, side: int) -> np.ndarray:
        phase = 2.0 * np.pi * t / period + side * np.pi
        return home[side][:3, 3] + radius * np.array([0.0, np.cos(phase) - np.cos(side * np.pi), np.sin(phase)])

    def chunk_at(stamp: float) -> ActionChunkData:
        actions = np.zeros((horizon, layout.dim))
        for i in range(horizon):
            for k, side in enumerate(("left", "right")):
                arm = layout.arm(side)
                actions[i, arm.position] = circle(stamp + i * action_dt, k)
                actions[i, arm.rot_col1] = home[k][:3, 0]
                actions[i, arm.rot_col2] = home[k][:3, 1]
                actions[i, arm.gripper.start] = 0.5
        return ActionChunkData(round(stamp * 1e9), action_dt, actions.astype(np.float32), layout.channel_names)

    drive = controller.ik.drive
    zeros = np.zeros(3)
    total = warmup + cycles
    cycle_s = np.zeros(total)
    cycle_cpu_s = np.zeros(total)
    qp_s = np.zeros(total)
    input_s = np.zeros(total)
    submit_s: list[float] = []
    modes: dict[str, int] = {}
    errors = np.zeros(total)
    next_chunk = 0.0
    t = 0.0
    gc_s: list[float] = []
    gc_in_cycle = np.zeros(total, dtype=bool)
    gc_running = [False]
    probe_s = np.zeros(total)
    probe = ConstantWork()

    def on_gc(phase: str, _info: dict[str, int]) -> None:
        if phase == "start" and gc_running[0]:
            gc_in_cycle[n] = True

    gc.collect()
    out_of_loop = OutOfLoopCollector()
    if collector == "outside":
        out_of_loop.enter()
    gc.callbacks.append(on_gc)
    bar = tqdm(range(total), desc="controller cycles", disable=not progress, mininterval=1.0)
    n = 0
    next_tick = time.perf_counter()
    for n in bar:
        t += dt
        t0 = time.perf_counter()
        controller.set_joint_state(t, names, joints)
        controller.set_odom(t, base)
        controller.set_wrench("left", t, zeros, zeros)
        controller.set_wrench("right", t, zeros, zeros)
        t1 = time.perf_counter()
        if t >= next_chunk:
            reason = controller.submit_chunk(chunk_at(t), t)
            submit_s.append(time.perf_counter() - t1)
            if reason:
                raise RuntimeError(f"benchmark chunk refused: {reason}")
            next_chunk = t + replan_period
        c2 = time.thread_time_ns()
        gc_running[0] = True
        t2 = time.perf_counter()
        out = controller.step(t)
        t3 = time.perf_counter()
        gc_running[0] = False
        cycle_cpu_s[n] = (time.thread_time_ns() - c2) * 1e-9
        cycle_s[n] = t3 - t2
        input_s[n] = t1 - t0
        qp_s[n] = out.status.qp_solve_time
        modes[out.status.mode] = modes.get(out.status.mode, 0) + 1
        errors[n] = max(out.status.left_position_error, out.status.right_position_error)
        # Kinematic robot: integrate joints and the differential-drive base (not timed).
        velocity = out.velocity
        joints[:n_act] += dt * velocity[:n_act]
        joints[n_act:] += dt * velocity[n_act:]
        v, w = drive.base_velocity(float(velocity[n_act]), float(velocity[n_act + 1]))
        base = base @ pin.exp6(pin.Motion(drive.twist_matrix @ np.array([v, w]) * dt)).homogeneous
        if probe_units:
            probe_s[n] = probe.timed(probe_units)
        t4 = time.perf_counter()
        if out_of_loop.after_cycle() >= 0:
            gc_s.append(time.perf_counter() - t4)
        if pause_every and n % pause_every == pause_every - 1:
            time.sleep(0.001)
        if paced:
            next_tick += dt
            delay = next_tick - time.perf_counter()
            if delay > 0.0:
                time.sleep(delay)
            else:  # late: the next cycle starts now (a timer does not run missed ticks in a burst)
                next_tick = time.perf_counter()
    gc.callbacks.remove(on_gc)
    out_of_loop.exit()
    timed = slice(warmup, total)
    cycle = _stats(cycle_s[timed])
    result: dict[str, object] = {
        "benchmark": "controller",
        "cycles": cycles,
        "warmup": warmup,
        "rate_hz": cfg.rate_hz,
        "cycle": cycle,
        "cycle_cpu_time": _stats(cycle_cpu_s[timed]),
        "qp_solve": _stats(qp_s[timed]),
        "inputs": _stats(input_s[timed]),
        "submit_chunk": _stats(np.array(submit_s)) | {"count": len(submit_s)},
        "gc": collector,
        "paced": paced,
        "period_s": dt if paced else 0.0,
        "qp_assembly": controller.ik.assembly,
        "qp_assembly_note": controller.ik.assembly_note,
        "gc_collections_in_cycles": int(gc_in_cycle[timed].sum()),
        "gc_after_cycle": (_stats(np.array(gc_s)) if gc_s else {}) | {"count": len(gc_s)},
        "budget_p99_us": BUDGET_P99_S * 1e6,
        "meets_budget": bool(cycle["p99_us"] <= BUDGET_P99_S * 1e6),
        "modes": modes,
        "tracking_fraction": modes.get(TRACKING, 0) / total,
        "max_position_error_mm": round(float(errors[timed].max() * 1e3), 3),
        "hand_circle": {"radius_m": radius, "period_s": period},
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
    }
    if probe_units:
        result["probe"] = _stats(probe_s[timed]) | {"units": probe_units, "p99_over_median": tail_ratio(probe_s[timed])}
        result["slow_window_correlation"] = slow_window_correlation(cycle_s[timed], probe_s[timed])
    if keep_samples:
        result["cycle_samples_s"] = cycle_s[timed].copy()
    return result


def tail_ratio(samples: np.ndarray) -> float:
    """p99 / median of per-cycle times: the tail the issue bounds by 2."""
    return round(float(np.percentile(samples, 99) / np.median(samples)), 3)


class ConstantWork:
    """A unit of constant work: the same small numpy products and Python arithmetic every call (no
    branches, no input), so the spread of its time is the machine's (preemption, caches, the
    hypervisor), not the work's. ``calibrate(target_s)`` picks how many units take about
    ``target_s``."""

    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self._a, self._b = rng.normal(size=(22, 22)), rng.normal(size=(22, 12))
        self._out = np.empty((22, 12))

    def unit(self) -> float:
        np.matmul(self._a, self._b, out=self._out)
        np.maximum(self._out, 0.0, out=self._out)
        return float(self._out[0, 0]) * 0.5 + 1.0

    def calibrate(self, target_s: float, probe: int = 2000) -> int:
        start = time.perf_counter()
        for _ in range(probe):
            self.unit()
        return max(1, round(target_s / ((time.perf_counter() - start) / probe)))

    def timed(self, units: int) -> float:
        """Wall-clock seconds of ``units`` units."""
        t0 = time.perf_counter()
        for _ in range(units):
            self.unit()
        return time.perf_counter() - t0


def reference_workload(target_s: float, cycles: int, warmup: int = 200) -> tuple[np.ndarray, int]:
    """Per-cycle wall-clock seconds of `ConstantWork` whose median is about ``target_s``, run
    after the benchmark's runs. Returns the timed cycles and the number of work units per cycle."""
    work = ConstantWork()
    units = work.calibrate(target_s)
    samples = np.array([work.timed(units) for _ in range(warmup + cycles)])
    return samples[warmup:], units


#: consecutive cycles per window of `slow_window_correlation` (1 s at 100 Hz)
SLOW_WINDOW = 100
#: a cycle slower than this factor times its series' median counts as slow
SLOW_FACTOR = 1.5


def slow_window_correlation(cycle_s: np.ndarray, probe_s: np.ndarray, window: int = SLOW_WINDOW,
                            factor: float = SLOW_FACTOR) -> float | None:
    """Pearson correlation, over windows of ``window`` consecutive cycles, between the fraction of
    the cycle's samples above ``factor`` × its median and the same fraction of the probe's (the
    constant work timed right after each cycle).

    Near 1: the cycle was slow in the stretches where constant work was slow too, i.e. the
    machine ran slower then (another tenant, the host's frequency), not the cycle's own work.
    Near 0 with slow cycles: the cycle's slowness is its own. None where either series has no
    slow windows at all (no variance to correlate)."""
    if cycle_s.shape != probe_s.shape or cycle_s.ndim != 1:
        raise ValueError(f"cycle and probe samples must be equal 1-D arrays, got {cycle_s.shape} and {probe_s.shape}")
    if window < 2 or len(cycle_s) < 2 * window:
        raise ValueError(f"need at least two windows of {window} samples, got {len(cycle_s)} samples")
    n = len(cycle_s) // window * window

    def fractions(x: np.ndarray) -> np.ndarray:
        return (x[:n] > factor * np.median(x)).reshape(-1, window).mean(axis=1)

    c, p = fractions(cycle_s), fractions(probe_s)
    if c.std() == 0.0 or p.std() == 0.0:
        return None
    return round(float(np.corrcoef(c, p)[0, 1]), 3)


def run(args: argparse.Namespace) -> int:
    if args.cycles < 1 or args.warmup < 0:
        raise SystemExit("mof bench controller: --cycles must be >= 1 and --warmup >= 0")
    if args.threads < 1:
        raise SystemExit("mof bench controller: --threads must be >= 1")
    # The matrices are tiny: BLAS threads only add overhead. numpy (and with it OpenBLAS, which
    # reads its environment once) is loaded already: set the count in the library.
    blas_threads = set_blas_threads(args.threads)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)  # for child processes
    realtime_error = request_realtime(BENCH_PRIORITY) if args.realtime else ""
    realtime = bool(args.realtime) and not realtime_error
    if realtime_error:
        print(f"mof bench controller: --realtime: {realtime_error}", file=sys.stderr)
    if args.repeats < 1:
        raise SystemExit("mof bench controller: --repeats must be >= 1")
    if not args.probe_us >= 0.0:
        raise SystemExit("mof bench controller: --probe-us must be >= 0")
    # calibrated before the runs, once, so that every run's probe is the same work
    probe_units = ConstantWork().calibrate(args.probe_us * 1e-6) if args.probe_us > 0 else 0
    runs: list[dict[str, object]] = []
    reference: tuple[np.ndarray, int] | None = None
    try:
        for _ in range(args.repeats):
            runs.append(run_benchmark(
                args.cycles, args.warmup, args.replan_period, args.radius, args.period, not args.json,
                pause_every=20 if realtime and not args.paced else 0, collector=args.gc, keep_samples=True,
                probe_units=probe_units, assembly=args.assembly, paced=args.paced,
            ))  # fmt: skip
        samples = [cast(np.ndarray, r.pop("cycle_samples_s")) for r in runs]
        # the cycles are the same in every run: what is slow in all of them is the code's own
        # cost; what is slow in one run only is the machine's
        fastest = np.min(samples, axis=0)
        if not args.no_reference:
            # as long as the code's own cycle: the median of the per-cycle minima over the runs
            reference = reference_workload(float(np.median(fastest)), args.cycles, args.warmup)
    finally:
        if realtime:
            leave_realtime()
    # the first run keeps the established fields; every run's figures and the tail come after
    result = runs[0]
    result["repeats"] = args.repeats
    result["p99_over_median"] = tail_ratio(samples[0])
    result["runs"] = [
        {k: cast(dict[str, float], r["cycle"])[k] for k in ("median_us", "p99_us", "p999_us")} | {"p99_over_median": tail_ratio(x)}
        | ({"probe_p99_over_median": cast(dict[str, float], r["probe"])["p99_over_median"],
            "slow_window_correlation": r["slow_window_correlation"]} if "probe" in r else {})
        for r, x in zip(runs, samples)
    ]
    result["meets_tail"] = bool(all(
        cast(dict[str, float], r["cycle"])["p99_us"] <= BUDGET_P99_S * 1e6 and tail_ratio(x) <= 2.0 for r, x in zip(runs, samples)
    ))  # fmt: skip
    if len(samples) > 1:
        result["cycle_min_over_repeats"] = _stats(fastest) | {"p99_over_median": tail_ratio(fastest)}
        r = np.corrcoef(np.stack(samples))
        result["repeat_correlation"] = round(float(r[np.triu_indices(len(samples), 1)].mean()), 3)
    if reference is not None:
        ref, units = reference
        result["reference_workload"] = _stats(ref) | {"p99_over_median": tail_ratio(ref), "units": units}
    result["realtime"] = realtime
    result["realtime_requested"] = bool(args.realtime)
    if realtime_error:
        result["realtime_error"] = realtime_error
    result["blas_threads"] = blas_threads
    if args.json:
        print(json.dumps(result))
    else:
        c = result["cycle"]
        print(
            f"controller cycle over {args.cycles} cycles: median {c['median_us']} µs, p99 {c['p99_us']} µs, "  # type: ignore[index]
            f"max {c['max_us']} µs (budget p99 ≤ {BUDGET_P99_S * 1e6:.0f} µs: "  # type: ignore[index]
            f"{'met' if result['meets_budget'] else 'MISSED'}); p99/median {result['p99_over_median']}"
            + (f", constant-work reference {result['reference_workload']['p99_over_median']}"  # type: ignore[index]
               if "reference_workload" in result else "")
            + "".join(f"\nrun {i}: p99/median {r['p99_over_median']}, probe {r['probe_p99_over_median']}, "
                      f"slow-window correlation {r['slow_window_correlation']}"
                      for i, r in enumerate(cast(list[dict[str, object]], result["runs"]), 1) if "probe_p99_over_median" in r)
        )
    return 0
