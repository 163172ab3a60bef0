"""``mof eval``: offline action error of a checkpoint on an episode store.

    mof eval CHECKPOINT --data STORE [--episodes A:B] [--max-windows N] [--seed S]
             [--batch-size B] [--device cpu] [--json]

CHECKPOINT is a checkpoint directory or a run directory (its ``latest``). Every window of the
chosen episodes (default: all; ``A:B`` is a Python-style range) is predicted with a seeded
generator and compared with the demonstration chunk: mean position error (m) and rotation
error (rad) per arm and overall (`mof_core.train.action_error`). ``--json`` prints one JSON
object; otherwise a short table.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="checkpoint directory, or a run directory (uses its 'latest')")
    parser.add_argument("--data", required=True, help="episode store (zarr directory)")
    parser.add_argument("--episodes", default=None, metavar="A:B", help="episode range, e.g. 40:50 (default: all)")
    parser.add_argument("--max-windows", type=int, default=None, help="evaluate at most N evenly spread windows")
    parser.add_argument("--seed", type=int, default=0)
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
    import torch

    from mof_core.data.sampler import SequenceSampler
    from mof_core.data.store import EpisodeStore
    from mof_core.train.action_error import evaluate_action_error, window_indices
    from mof_core.train.checkpoint import load_checkpoint
    from mof_core.train.setup import check_store_fits

    torch.set_num_threads(2)
    loaded = load_checkpoint(args.checkpoint, device=args.device)
    policy = loaded.policy
    store = EpisodeStore.open(args.data)
    check_store_fits(policy.config, store)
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
