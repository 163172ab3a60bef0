"""A real checkpoint for the node tests, made with the project's own commands and cached per session.

`loop_checkpoint(base)` returns, in order of preference:
1. ``$MOF_TEST_CHECKPOINT`` when set (a checkpoint directory),
2. the checkpoint shipped with the repository for lift_tray (`mof_ros.sim_config.SHIPPED_DIR`),
   made by ``scripts/main-job --ship``, when it still loads (a warning says why when not),
3. one trained here: ``mof demos --task lift_tray --episodes 2 --low-dim`` then ``mof train tiny``
   with the loop's horizon (16) for a few steps, under ``base`` (pytest's session temp dir),
   built once per session behind a file lock so the test modules share it.
"""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import warnings
from pathlib import Path

from mof_ros.sim_config import SHIPPED_DIR

REPO_ROOT = Path(__file__).resolve().parents[2]
TASK = "lift_tray"
TRAIN_STEPS = 30


def _run(args: list[str], log: Path) -> None:
    with open(log, "ab") as out:
        proc = subprocess.run([sys.executable, "-m", "mof_core.cli", *args], cwd=REPO_ROOT, stdout=out,
                              stderr=subprocess.STDOUT, timeout=600, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"mof {' '.join(args)} failed (exit {proc.returncode}); see {log}:\n{log.read_text()[-3000:]}")


def train_checkpoint(base: Path, steps: int = TRAIN_STEPS) -> Path:
    """demos + tiny training under ``base``; returns the run directory (its ``latest`` checkpoint)."""
    base.mkdir(parents=True, exist_ok=True)
    run_dir = base / "train"
    with open(base / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (run_dir / "latest" / "config.json").exists():
            return run_dir
        log = base / "make.log"
        _run(["demos", "--task", TASK, "--episodes", "2", "--out", str(base / "demos"), "--low-dim", "--overwrite",
              "--json"], log)
        _run(["train", "tiny", "--data", str(base / "demos"), "--out", str(run_dir), "--steps", str(steps),
              "--no-progress", "--set", "policy.horizon=16", "--set", "policy.n_action_steps=8"], log)
    return run_dir


def loop_checkpoint(base: Path) -> Path:
    env = os.environ.get("MOF_TEST_CHECKPOINT", "")
    if env:
        return Path(env)
    shipped = SHIPPED_DIR / TASK
    if (shipped / "config.json").exists():
        from mof_core.train.checkpoint import load_policy

        try:
            load_policy(shipped)
            return shipped
        except (ValueError, FileNotFoundError) as exc:  # e.g. made before a policy config change
            warnings.warn(f"shipped checkpoint {shipped} does not load ({exc}); training one for the test; "
                          "remake it with scripts/main-job --ship", stacklevel=2)
    return train_checkpoint(base / "mof-loop-checkpoint")
