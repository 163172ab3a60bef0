"""`mof demos`: scripted demonstrations executed by the whole-body controller, written to an
episode store.

    mof demos --task lift_tray --episodes 30 --out data/lift_tray --low-dim --json

Each demonstration runs the task's `ScriptedPolicy` through `sim_bridge.closed_loop.ClosedLoop`:
the chunks go through the same scheduler, low-pass filter and whole-body IK as deployment
(`WholeBodyController`, configured as `mof sim` configures controller_node), replanned from the
live state every 1.6 s of sim time, with no inference latency; so what is recorded is what the
controller executes, and the house has one IK. Recorded at each 0.2 s action step: the
observation (EE poses, grippers, base pose, joints, ``objects/<name>`` in the base frame, images
unless ``--low-dim``) and the action the controller was given for that step (odometry frame).

Episode i runs with seed ``--seed + i`` (training seeds only; the held-out evaluation range of
`sim_bridge.tasks.EVAL_SEEDS` is refused). An episode is stored only if the task succeeded and
its peak wrist force over every 10 ms control cycle stayed at or under ``--max-wrist-force``
(default 60 N): no demonstration may teach a collision (``--keep-failures`` also stores failed
ones, never a refused one). ``--json`` prints {"task", "episodes", "successes", "success_rate",
"out", "stored", "refused", "peak_wrist_force_n", "per_episode": [{seed, success,
peak_wrist_force_n, stored, refused}], ...} (episodes = attempted, success_rate = successes /
episodes).

``--workers W`` runs the episodes in W processes (multiprocessing spawn, one simulator and
controller each); the main process stores them in seed order, so the store is the same for any W.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sim_bridge.tasks import TASKS

    parser.add_argument("--task", required=True, choices=sorted(TASKS), help="task to demonstrate")
    parser.add_argument("--episodes", type=int, required=True, help="number of scripted episodes to run")
    parser.add_argument("--out", required=True, help="episode store (zarr directory) to create")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode (episode i uses seed+i)")
    parser.add_argument("--low-dim", action="store_true", help="no cameras: a low-dimensional store (fast)")
    parser.add_argument("--image-size", type=int, nargs=2, default=(84, 84), metavar=("H", "W"))
    parser.add_argument("--model", default=None, help="RB-Y1 MJCF file or MuJoCo Menagerie root")
    parser.add_argument("--max-wrist-force", type=float, default=60.0,
                        help="refuse an episode whose wrist force ever exceeds this (N, default 60)")  # fmt: skip
    parser.add_argument("--keep-failures", action="store_true", help="also store failed demonstrations")
    parser.add_argument("--workers", type=int, default=1,
                        help="worker processes (one simulator each); the store does not depend on it")  # fmt: skip
    parser.add_argument("--overwrite", action="store_true", help="replace an existing store at --out")
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


@dataclass(frozen=True)
class DemoSpec:
    """What a worker needs to build its simulator and judge its episodes (picklable)."""

    task: str
    model: str | None
    cameras: tuple[str, ...]
    image_size: tuple[int, int]
    max_wrist_force: float
    keep_failures: bool


_DEMO: tuple[Any, DemoSpec] | None = None


def _init_worker(spec: DemoSpec) -> None:
    """Build this process's simulator and the scripted closed loop of `spec.task`."""
    global _DEMO
    from sim_bridge.closed_loop import ClosedLoop, ClosedLoopConfig
    from sim_bridge.model import SimModelConfig
    from sim_bridge.scripted import ACTION_DT
    from sim_bridge.scripted_policy import ScriptedPolicy
    from sim_bridge.sim_env import SimEnv

    env = SimEnv(spec.task, SimModelConfig(model_path=spec.model, cameras=spec.cameras, image_size=spec.image_size))
    loop_config = ClosedLoopConfig(action_dt=ACTION_DT, zero_latency=True, stop_on_success=False,
                                   stop_when_finished=True, record=True)  # fmt: skip
    _DEMO = (ClosedLoop(spec.task, ScriptedPolicy(spec.task, action_dt=ACTION_DT), loop_config, env=env), spec)


def _run_seed(seed: int) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """One demonstration: its summary entry and, unless it is refused, its arrays to store."""
    assert _DEMO is not None, "worker not initialised"
    loop, spec = _DEMO
    result = loop.run_episode(seed)
    refused = ""
    if result.peak_wrist_force_n > spec.max_wrist_force:
        refused = f"peak wrist force {result.peak_wrist_force_n:.1f} N > {spec.max_wrist_force:g} N"
    elif result.guard_latched:
        refused = f"guard latched: {result.guard_reason}"
    elif not result.success and not spec.keep_failures:
        refused = "task failed"
    entry = {"seed": seed, "success": result.success, "peak_wrist_force_n": round(result.peak_wrist_force_n, 2),
             "base_travel_m": round(result.base_travel_m, 4), "stored": not refused, "refused": refused}  # fmt: skip
    return entry, (None if refused else result.arrays())


def _close_inline_demo() -> None:
    global _DEMO
    if _DEMO is not None:
        _DEMO[0].env.close()
        _DEMO = None


def _episodes(spec: DemoSpec, seeds: list[int], workers: int) -> Iterator[tuple[dict[str, Any], dict[str, Any] | None]]:
    """The episodes of ``seeds`` in seed order (the store's order does not depend on timing)."""
    from sim_bridge.seed_pool import map_seeds

    return map_seeds(_init_worker, (spec,), _run_seed, seeds, workers, ordered=True, finalize=_close_inline_demo)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from mof_core.action_space import ActionLayout
    from mof_core.data.store import EpisodeStore
    from sim_bridge.model import CAMERA_NAMES
    from sim_bridge.scripted import ACTION_DT
    from sim_bridge.tasks import EVAL_SEEDS, TASKS, is_eval_seed

    if args.episodes < 1:
        print("mof demos: --episodes must be >= 1", file=sys.stderr)
        return 2
    if not (math.isfinite(args.max_wrist_force) and args.max_wrist_force > 0):
        print(f"mof demos: --max-wrist-force must be > 0 N, got {args.max_wrist_force}", file=sys.stderr)
        return 2
    seeds = [args.seed + i for i in range(args.episodes)]
    if args.seed < 0 or any(is_eval_seed(s) for s in seeds):
        print(
            f"mof demos: seeds {seeds[0]}..{seeds[-1]} must be >= 0 and outside the held-out evaluation range "
            f"{EVAL_SEEDS.start}..{EVAL_SEEDS.stop - 1}",
            file=sys.stderr,
        )
        return 2
    if args.workers < 1:
        print(f"mof demos: --workers must be >= 1, got {args.workers}", file=sys.stderr)
        return 2
    cameras = () if args.low_dim else CAMERA_NAMES
    out = Path(args.out)
    try:
        store = EpisodeStore.create(
            out, layout=ActionLayout.bimanual(), cameras=cameras, image_size=tuple(args.image_size),
            action_dt=ACTION_DT, robot_model="rby1a", task=args.task, overwrite=args.overwrite,
            objects=TASKS[args.task].objects,
        )  # fmt: skip
    except FileExistsError as exc:
        print(f"mof demos: {exc}", file=sys.stderr)
        return 2
    spec = DemoSpec(task=args.task, model=args.model, cameras=tuple(cameras), image_size=tuple(args.image_size),
                    max_wrist_force=args.max_wrist_force, keep_failures=args.keep_failures)  # fmt: skip
    keys = store.keys
    successes = stored = 0
    per_episode: list[dict[str, object]] = []
    start = time.monotonic()
    bar = tqdm(total=len(seeds), desc=f"demos {args.task}", unit="ep", file=sys.stderr)
    for entry, arrays in _episodes(spec, seeds, args.workers):
        successes += int(entry["success"])
        if arrays is not None:
            store.add_episode({k: arrays[k] for k in keys}, seed=entry["seed"], success=entry["success"])
            stored += 1
        per_episode.append(entry)
        bar.update(1)
        bar.set_postfix(success=f"{successes}/{len(per_episode)}", stored=stored)
    bar.close()
    elapsed = time.monotonic() - start
    stored_peaks = [float(e["peak_wrist_force_n"]) for e in per_episode if e["stored"]]  # type: ignore[arg-type]
    summary = {
        "task": args.task,
        "episodes": args.episodes,
        "successes": successes,
        "success_rate": successes / args.episodes,
        "out": str(out),
        "stored": stored,
        "refused": sum(1 for e in per_episode if e["refused"]),
        "max_wrist_force_n": args.max_wrist_force,
        "peak_wrist_force_n": max(float(e["peak_wrist_force_n"]) for e in per_episode),  # type: ignore[arg-type]
        "stored_peak_wrist_force_n": max(stored_peaks) if stored_peaks else None,
        "per_episode": per_episode,
        "seconds": round(elapsed, 2),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{args.task}: {successes}/{args.episodes} scripted successes, {stored} episodes stored in {out}, "
              f"{summary['refused']} refused ({elapsed:.1f} s)")  # fmt: skip
        for e in per_episode:
            if e["refused"]:
                print(f"  seed {e['seed']}: {e['refused']}")
    return 0
