"""`mof demos`: generate scripted demonstrations in simulation and write an episode store.

    mof demos --task lift_tray --episodes 30 --out data/lift_tray --low-dim --json

Episode i runs with seed ``--seed + i`` (training seeds only; the held-out evaluation range of
`sim_bridge.tasks.EVAL_SEEDS` is refused). Only successful demonstrations are stored unless
``--keep-failures``; ``--json`` prints {"task", "episodes", "successes", "success_rate", "out"}
(episodes = attempted, success_rate = successes / episodes) plus the stored count and timing.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sim_bridge.tasks import TASKS

    parser.add_argument("--task", required=True, choices=sorted(TASKS), help="task to demonstrate")
    parser.add_argument("--episodes", type=int, required=True, help="number of scripted episodes to run")
    parser.add_argument("--out", required=True, help="episode store (zarr directory) to create")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode (episode i uses seed+i)")
    parser.add_argument("--low-dim", action="store_true", help="no cameras: a low-dimensional store (fast)")
    parser.add_argument("--image-size", type=int, nargs=2, default=(84, 84), metavar=("H", "W"))
    parser.add_argument("--model", default=None, help="RB-Y1 MJCF file or MuJoCo Menagerie root")
    parser.add_argument("--keep-failures", action="store_true", help="also store failed demonstrations")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing store at --out")
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from mof_core.action_space import ActionLayout
    from mof_core.data.store import EpisodeStore
    from sim_bridge.model import CAMERA_NAMES, SimModelConfig
    from sim_bridge.scripted import ACTION_DT, ScriptedDemo
    from sim_bridge.sim_env import SimEnv
    from sim_bridge.tasks import EVAL_SEEDS, is_eval_seed

    if args.episodes < 1:
        print("mof demos: --episodes must be >= 1", file=sys.stderr)
        return 2
    seeds = [args.seed + i for i in range(args.episodes)]
    if args.seed < 0 or any(is_eval_seed(s) for s in seeds):
        print(
            f"mof demos: seeds {seeds[0]}..{seeds[-1]} must be >= 0 and outside the held-out evaluation range "
            f"{EVAL_SEEDS.start}..{EVAL_SEEDS.stop - 1}",
            file=sys.stderr,
        )
        return 2
    cameras = () if args.low_dim else CAMERA_NAMES
    config = SimModelConfig(model_path=args.model, cameras=cameras, image_size=tuple(args.image_size))
    out = Path(args.out)
    try:
        store = EpisodeStore.create(
            out, layout=ActionLayout.bimanual(), cameras=cameras, image_size=tuple(args.image_size),
            action_dt=ACTION_DT, robot_model="rby1a", task=args.task, overwrite=args.overwrite,
        )  # fmt: skip
    except FileExistsError as exc:
        print(f"mof demos: {exc}", file=sys.stderr)
        return 2
    env = SimEnv(args.task, config)
    demo = ScriptedDemo(env)
    successes = 0
    stored = 0
    start = time.monotonic()
    bar = tqdm(seeds, desc=f"demos {args.task}", unit="ep", file=sys.stderr)
    for seed in bar:
        record = demo.run(seed, record=True, images=not args.low_dim)
        successes += int(record.success)
        if record.success or args.keep_failures:
            store.add_episode(record.arrays(), seed=seed, success=record.success)
            stored += 1
        bar.set_postfix(success=f"{successes}/{bar.n + 1}")
    env.close()
    elapsed = time.monotonic() - start
    summary = {
        "task": args.task,
        "episodes": args.episodes,
        "successes": successes,
        "success_rate": successes / args.episodes,
        "out": str(out),
        "stored": stored,
        "seconds": round(elapsed, 2),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{args.task}: {successes}/{args.episodes} scripted successes, {stored} episodes stored in {out} ({elapsed:.1f} s)")
    return 0
