"""``mof train``: train a MoF policy or a baseline on an episode store.

    mof train CONFIG --data STORE --out RUN_DIR [--set section.key=value ...] [--steps N]
              [--seed S] [--resume [CHECKPOINT]] [--val-episodes N] [--no-progress]

CONFIG is a preset ``NAME[:VARIANT]`` (``tiny``, ``small``, ``paper``, ``real``, with a variant
such as ``dp_left``, ``mof_ensemble``, ``ortho_proj``; see `mof_core.train.config`) or a JSON
run config ``{"policy": {...}, "train": {...}}``. ``--set`` overrides any field
(``--set train.lr=3e-4 --set policy.horizon=32``). ``--resume`` without a path continues from
``RUN_DIR/latest``; the run config then comes from the checkpoint (``--steps`` may extend it).

Multi-process: ``torchrun --standalone --nproc_per_node=2 -m mof_core.train.cli CONFIG …``
(gloo on CPU, NCCL on GPUs; see `mof_core.train.ddp`).

Prints one JSON line with the run's summary on stdout at the end (rank 0).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from mof_core.train.config import RunConfig, TrainConfig, load_run_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="preset NAME[:VARIANT] (tiny, small, paper, real) or a JSON run config file")
    parser.add_argument("--data", required=True, help="episode store (zarr directory) to train on")
    parser.add_argument("--out", required=True, help="run directory: checkpoints/, latest, metrics.jsonl")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field, e.g. train.lr=3e-4 or policy.horizon=32 (repeatable)")
    parser.add_argument("--steps", type=int, help="optimizer steps (overrides train.steps)")
    parser.add_argument("--seed", type=int, help="seed (overrides train.seed)")
    parser.add_argument("--resume", nargs="?", const="", default=None, metavar="CHECKPOINT",
                        help="resume from CHECKPOINT (default: OUT/latest)")
    parser.add_argument("--val-episodes", type=int, help="hold out the last N episodes for a validation loss")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")


def _with_cli_overrides(run: RunConfig, args: argparse.Namespace) -> RunConfig:
    changes: dict[str, Any] = {}
    if args.steps is not None:
        changes["steps"] = args.steps
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.val_episodes is not None:
        changes["val_episodes"] = args.val_episodes
    if changes:
        run = RunConfig(policy=run.policy, train=TrainConfig.from_dict({**run.train.to_dict(), **changes}), name=run.name)
    return run


def run(args: argparse.Namespace) -> int:
    from mof_core.data.store import EpisodeStore
    from mof_core.train.checkpoint import LATEST, load_checkpoint
    from mof_core.train.ddp import init_distributed, shutdown_distributed
    from mof_core.train.setup import prepare_training

    resume = None
    if args.resume is not None and args.overrides:
        raise SystemExit("mof train: --set cannot change a resumed run (its config comes from the checkpoint)")
    try:  # the inputs: a missing or broken one is one line with the reason, before anything is written
        if args.resume is not None:
            resume_path = Path(args.resume) if args.resume else Path(args.out) / LATEST
            resume = load_checkpoint(resume_path, for_resume=True)
            run_config = resume.run_config
        else:
            run_config = load_run_config(args.config, args.overrides)
        run_config = _with_cli_overrides(run_config, args)
        store = EpisodeStore.open(args.data)
    except (FileNotFoundError, ValueError) as exc:
        print(f"mof train: {exc}", file=sys.stderr)
        return 2
    ctx = init_distributed(run_config.train.device)
    try:
        t0 = time.monotonic()
        setup = prepare_training(run_config, store, resume=resume, progress=not args.no_progress)
        from mof_core.train.loop import train

        result = train(setup.policy, setup.sampler, setup.normalizer, run_config, args.out, ctx=ctx, resume=resume,
                       val_sampler=setup.val_sampler, progress=not args.no_progress,
                       extra={"data": str(Path(args.data).resolve()), "train_episodes": len(setup.sampler.episodes)})
        if ctx.is_main:
            summary = {
                "run": run_config.name, "steps": result.steps, "final_loss": result.final_loss,
                "checkpoint": str(result.checkpoint) if result.checkpoint else None,
                "train_windows": len(setup.sampler), "world_size": ctx.world_size,
                "wall_s": round(time.monotonic() - t0, 2),
            }
            print(json.dumps(summary), flush=True)
    finally:
        shutdown_distributed(ctx)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mof train", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
