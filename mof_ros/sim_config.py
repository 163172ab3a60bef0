"""What one `mof sim` run does: its configuration, where its checkpoint is, and its node command lines.

The node list, executables and parameter files come from `mof_ros.stack` (shared with the launch
files); this module adds what a run sets on top: the task (and what it sets on the controller,
`sim_bridge.tasks.controller_overrides`), the cameras the policy reads (the sim renders only
those), and the policy (a checkpoint, or the task's scripted demonstrator).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from mof_ros import stack

REPO_ROOT = stack.REPO_ROOT
#: where README command 1 (scripts/main-job) leaves its checkpoint, per task.
MAIN_JOB_DIR = REPO_ROOT / "runs" / "main-job"
#: a small checkpoint shipped with the repository, per task (remade by scripts/main-job --ship).
SHIPPED_DIR = REPO_ROOT / "checkpoints"
DEFAULT_TASK = "lift_tray"
#: episode time limit = this x the task's scripted-demo length, unless --episode-time is given
#: (a learned policy replans and waits for inference).
TIME_LIMIT_FACTOR = 2.0

PolicyKind = Literal["learned", "scripted"]
POLICY_KINDS: tuple[PolicyKind, ...] = ("learned", "scripted")


@dataclass(frozen=True)
class SimRunConfig:
    """One `mof sim` run (times in seconds; ``episode_time`` 0: the task's limit).

    ``policy``: ``learned`` runs the trained policy in ``checkpoint``; ``scripted`` runs the
    task's scripted demonstrator in policy_node (no checkpoint).
    """

    task: str
    checkpoint: Path | None
    episodes: int
    out_dir: Path
    seed: int | None = None
    episode_time: float = 0.0
    startup_timeout: float = 120.0
    device: str = "cpu"
    replan_period: float = 1.6
    record: bool = True
    policy_threads: int = 1
    #: cameras the checkpoint uses (the sim renders only those; none: the low-dimensional sim).
    cameras: tuple[str, ...] = ()
    policy: PolicyKind = "learned"

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.episode_time < 0:
            raise ValueError(f"--episode-time must be >= 0 s, got {self.episode_time}")
        if not self.replan_period > 0:
            raise ValueError(f"--replan-period must be > 0 s, got {self.replan_period}")
        if self.policy not in POLICY_KINDS:
            raise ValueError(f"--policy must be one of {list(POLICY_KINDS)}, got {self.policy!r}")
        if self.policy == "learned" and self.checkpoint is None:
            raise ValueError("the learned policy needs a checkpoint")
        if self.policy == "scripted" and self.cameras:
            raise ValueError("the scripted policy reads no cameras")
        if self.policy_threads < 1:
            raise ValueError(f"--policy-threads must be >= 1, got {self.policy_threads}")


def resolve_checkpoint(task: str, checkpoint: str | None) -> Path:
    """``checkpoint`` if given, else the main job's, else the shipped one; FileNotFoundError naming all."""
    if checkpoint:
        path = Path(checkpoint).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"checkpoint {path} does not exist")
        return path
    candidates = [MAIN_JOB_DIR / task / "checkpoint", SHIPPED_DIR / task]
    for path in candidates:
        if path.exists():
            return path
    raise FileNotFoundError(
        f"no checkpoint for task {task!r}: give --checkpoint, or run scripts/main-job (writes "
        f"{candidates[0]}), or ship one at {candidates[1]}, or run the scripted policy (--policy scripted)"
    )


def checkpoint_cameras(checkpoint: Path) -> tuple[str, ...]:
    """Cameras a checkpoint's policy reads (``images/<name>`` keys), from its config.json."""
    from mof_core.train.checkpoint import read_checkpoint_config

    _, config = read_checkpoint_config(checkpoint)
    cameras = config["run"]["policy"].get("vision", {}).get("cameras", [])
    return tuple(str(c["name"] if isinstance(c, dict) else c) for c in cameras)


def task_time_limit(task: str) -> float:
    """The task's own time limit (s of sim time) from sim_bridge's task registry."""
    from sim_bridge.tasks import TASKS

    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {sorted(TASKS)}")
    return float(TASKS[task].time_limit)


def node_commands(cfg: SimRunConfig) -> dict[str, list[str]]:
    """The stack's node command lines for this run, in start order (sim time; the sim publishes /clock)."""
    from sim_bridge.tasks import controller_overrides, make_task

    sim_bridge: dict[str, Any] = {"task": cfg.task}
    if cfg.cameras:
        sim_bridge.update(low_dim=False, cameras=list(cfg.cameras))
    else:
        sim_bridge["low_dim"] = True  # the policy uses no images: no rendering
    policy: dict[str, Any] = {"replan_period": cfg.replan_period, "num_threads": cfg.policy_threads}
    if cfg.policy == "scripted":
        policy.update(policy="scripted", task=cfg.task)
    else:
        policy.update(checkpoint=str(cfg.checkpoint), device=cfg.device)
    overrides = {
        "sim_bridge_node": sim_bridge,
        # what the task sets on the controller (a fixed-base task: the upper body only), as the
        # in-process loop (sim_bridge.closed_loop.sim_controller_config) and sim.launch.py do
        "controller_node": controller_overrides(make_task(cfg.task)),
        "policy_node": policy,
    }
    return stack.commands(sim=True, overrides=overrides)
