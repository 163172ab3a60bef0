"""``mof eval``: offline action error of a checkpoint on an episode store, or the paper's
closed-loop protocol over the last checkpoints of a run.

    mof eval CHECKPOINT --data STORE [--episodes A:B] [--max-windows N] [--seed S]
             [--batch-size B] [--device cpu] [--json]
    mof eval --closed-loop RUN_DIR --task T [--last-k 3] [--episodes 20] [--seed 1000000 | --seeds S …]
             [--workers W] [--zero-latency] [--report table.md] [--json]

CHECKPOINT is a checkpoint directory or a run directory (its ``latest``). Every window of the
chosen episodes (default: all; ``A:B`` is a Python-style range) is predicted with a seeded
generator and compared with the demonstration chunk: mean position error (m) and rotation
error (rad) per arm and overall (`mof_core.train.action_error`). ``--json`` prints one JSON
object; otherwise a short table.

``--closed-loop RUN_DIR``: the last ``--last-k`` checkpoints of the run (``RUN_DIR/checkpoints/
step_*``, by step) each run the same held-out episodes (``--episodes`` seeds from ``--seed``, or
the ``--seeds`` given; all in `sim_bridge.tasks.EVAL_SEEDS`) through `mof rollout`'s closed loop
(sim + whole-body controller + policy in lockstep). Per checkpoint: success rate p with its
binomial standard error √(p(1−p)/n); over the checkpoints: the mean of their rates ± its
standard error s/√k (s the rates' sample standard deviation; the paper reports mean ± SE over
checkpoints), and the pooled rate over all k·n episodes ± √(p(1−p)/(k·n)). One Markdown table
(printed, and written to ``--report``), or one JSON object with ``--json`` (it carries the table).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", nargs="?", default=None,
                        help="checkpoint directory, or a run directory (uses its 'latest')")  # fmt: skip
    parser.add_argument("--data", default=None, help="episode store (zarr directory); offline evaluation")
    parser.add_argument("--episodes", default=None,
                        help="offline: episode range A:B (default all); --closed-loop: episodes per checkpoint (20)")  # fmt: skip
    parser.add_argument("--max-windows", type=int, default=None, help="evaluate at most N evenly spread windows")
    parser.add_argument("--seed", type=int, default=None,
                        help="offline: sampling seed (0); --closed-loop: first held-out seed (1000000)")  # fmt: skip
    parser.add_argument("--closed-loop", default=None, metavar="RUN_DIR",
                        help="closed-loop evaluation of the run's last checkpoints (see --task, --last-k)")  # fmt: skip
    parser.add_argument("--task", default=None, help="--closed-loop: the task to roll out")
    parser.add_argument("--last-k", type=int, default=3, help="--closed-loop: how many of the last checkpoints (3)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="--closed-loop: explicit held-out seeds")
    parser.add_argument("--workers", type=int, default=1, help="--closed-loop: worker processes")
    parser.add_argument("--zero-latency", action="store_true", help="--closed-loop: no sim time during inference")
    parser.add_argument("--episode-time", type=float, default=None, help="--closed-loop: sim seconds per episode")
    parser.add_argument("--report", default=None, help="--closed-loop: also write the Markdown table here")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def parse_episode_range(text: str | None, n_episodes: int) -> list[int]:
    """``"A:B"`` (Python slice semantics, negative allowed) → episode indices; refuses empty ranges."""
    if text is None:
        return list(range(n_episodes))
    parts = text.split(":")
    if len(parts) != 2:
        raise ValueError(f"--episodes must look like A:B, got {text!r}")
    try:
        a = int(parts[0]) if parts[0] else None
        b = int(parts[1]) if parts[1] else None
    except ValueError:
        raise ValueError(f"--episodes must look like A:B with integers, got {text!r}") from None
    eps = list(range(n_episodes))[slice(a, b)]
    if not eps:
        raise ValueError(f"--episodes {text!r} selects no episode of the {n_episodes} in the store")
    return eps


def run(args: argparse.Namespace) -> int:
    if args.closed_loop is not None:
        return run_closed_loop(args)
    if args.checkpoint is None or args.data is None:
        print("mof eval: give CHECKPOINT --data STORE (offline) or --closed-loop RUN_DIR --task T", file=sys.stderr)
        return 2
    if args.seed is None:
        args.seed = 0
    import torch

    from mof_core.data.sampler import SequenceSampler
    from mof_core.data.store import EpisodeStore
    from mof_core.train.action_error import evaluate_action_error, window_indices
    from mof_core.train.checkpoint import load_checkpoint
    from mof_core.train.setup import check_store_fits

    torch.set_num_threads(2)
    try:  # the inputs: a missing or broken one is one line with the reason
        store = EpisodeStore.open(args.data)
        loaded = load_checkpoint(args.checkpoint, device=args.device)
        check_store_fits(loaded.policy.config, store)
    except (FileNotFoundError, ValueError) as exc:
        print(f"mof eval: {exc}", file=sys.stderr)
        return 2
    policy = loaded.policy
    episodes = parse_episode_range(args.episodes, store.n_episodes)
    cfg = policy.config
    sampler = SequenceSampler(store, n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon, keys=cfg.obs_keys, episodes=episodes)
    idx = window_indices(len(sampler), args.max_windows)
    err = evaluate_action_error(policy, sampler, idx, seed=args.seed, batch_size=args.batch_size, device=args.device,
                                progress=not args.json)
    result = {"checkpoint": str(loaded.directory), "step": loaded.config.get("step"), "policy": cfg.name,
              "episodes": [episodes[0], episodes[-1] + 1], **err.to_dict()}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{cfg.name} @ step {result['step']}: {err.n_windows} windows")
        print(f"  position error {err.position_error_m:.4f} m   rotation error {err.rotation_error_rad:.4f} rad   "
              f"gripper {err.gripper_error:.4f}")
        for arm in err.per_arm_position_error_m:
            print(f"  {arm:>6}: {err.per_arm_position_error_m[arm]:.4f} m  {err.per_arm_rotation_error_rad[arm]:.4f} rad")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mof eval", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())


def last_checkpoints(run_dir: str | Path, k: int) -> list[Path]:
    """The last ``k`` checkpoint directories of a run (``checkpoints/step_*``, by step)."""
    if k < 1:
        raise ValueError(f"--last-k must be >= 1, got {k}")
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        raise FileNotFoundError(f"{run_dir} is not a training run: it has no checkpoints/ directory")
    found = []
    for path in root.iterdir():
        name = path.name
        if path.is_dir() and name.startswith("step_") and name[5:].isdigit():
            found.append((int(name[5:]), path))
    if not found:
        raise FileNotFoundError(f"{root} holds no step_* checkpoint")
    return [p for _, p in sorted(found)[-k:]]


def aggregate(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean ± SE of the checkpoints' success rates and the pooled rate ± its binomial SE."""
    rates = [float(r["success_rate"]) for r in rows]
    k = len(rates)
    total = sum(int(r["episodes"]) for r in rows)
    pooled = sum(int(r["successes"]) for r in rows) / total
    return {
        "checkpoints": k,
        "mean_success_rate": sum(rates) / k,
        "se_across_checkpoints": statistics.stdev(rates) / math.sqrt(k) if k > 1 else None,
        "pooled_success_rate": pooled,
        "pooled_se": math.sqrt(pooled * (1.0 - pooled) / total),
        "episodes": total,
    }


def markdown_table(task: str, rows: Sequence[dict[str, Any]], total: dict[str, Any]) -> str:
    lines = [
        f"| {task}: checkpoint | step | successes | success rate ± SE | guard latches | peak wrist force (N) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(f"| {Path(r['checkpoint']).name} | {r['step']} | {r['successes']}/{r['episodes']} | "
                     f"{100 * r['success_rate']:.0f} ± {100 * r['success_rate_se']:.0f} % | {r['guard_latches']} | "
                     f"{r['peak_wrist_force_n']:.1f} |")  # fmt: skip
    se = total["se_across_checkpoints"]
    mean = f"{100 * total['mean_success_rate']:.0f}" + (f" ± {100 * se:.0f}" if se is not None else "")
    lines.append(f"| mean over {total['checkpoints']} checkpoints | | | {mean} % | | |")
    lines.append(f"| pooled ({total['episodes']} episodes) | | | {100 * total['pooled_success_rate']:.0f} ± "
                 f"{100 * total['pooled_se']:.0f} % | | |")  # fmt: skip
    return "\n".join(lines)


def run_closed_loop(args: argparse.Namespace) -> int:
    from sim_bridge.rollout_cli import RolloutSpec, eval_seeds, run_episodes, summarize
    from sim_bridge.tasks import EVAL_SEEDS, TASKS, is_eval_seed

    try:
        if args.task not in TASKS:
            raise ValueError(f"--closed-loop needs --task, one of {sorted(TASKS)} (got {args.task!r})")
        if args.data is not None or args.checkpoint is not None:
            raise ValueError("--closed-loop takes a RUN_DIR, not CHECKPOINT or --data")
        if args.seeds is not None:
            seeds = list(args.seeds)
            bad = [s for s in seeds if not is_eval_seed(s)]
            if bad:
                raise ValueError(f"seeds {bad} are outside the held-out range {EVAL_SEEDS.start}..{EVAL_SEEDS.stop - 1}")
        else:
            episodes = int(args.episodes) if args.episodes is not None else 20
            seeds = eval_seeds(EVAL_SEEDS.start if args.seed is None else args.seed, episodes)
        checkpoints = last_checkpoints(args.closed_loop, args.last_k)
    except (ValueError, FileNotFoundError) as exc:
        print(f"mof eval: {exc}", file=sys.stderr)
        return 2
    from mof_core.train.checkpoint import read_checkpoint_config

    rows: list[dict[str, Any]] = []
    for path in checkpoints:
        _, config = read_checkpoint_config(path)
        spec = RolloutSpec(task=args.task, checkpoint=str(path), zero_latency=args.zero_latency,
                           episode_time=args.episode_time, device=args.device)  # fmt: skip
        per_episode = run_episodes(spec, seeds, args.workers, progress=not args.json)
        rows.append({"checkpoint": str(path), "step": config.get("step"), **summarize(per_episode),
                     "per_episode": per_episode})  # fmt: skip
    total = aggregate(rows)
    table = markdown_table(args.task, rows, total)
    if args.report:
        Path(args.report).write_text(table + "\n")
    result = {"run_dir": str(args.closed_loop), "task": args.task, "seeds": seeds, **total, "table": table,
              "per_checkpoint": rows}  # fmt: skip
    if args.json:
        print(json.dumps(result))
    else:
        print(table)
    return 0
