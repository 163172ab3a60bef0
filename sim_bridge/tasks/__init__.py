"""Simulated tasks by name."""

from __future__ import annotations

from sim_bridge.tasks.base import EVAL_SEEDS, TRAIN_SEEDS, Task, is_eval_seed
from sim_bridge.tasks.controller import controller_overrides
from sim_bridge.tasks.lift_tray import LiftTray
from sim_bridge.tasks.pouring import Pouring
from sim_bridge.tasks.serving import Serving

TASKS: dict[str, type[Task]] = {LiftTray.name: LiftTray, Serving.name: Serving, Pouring.name: Pouring}


def make_task(task: str | Task) -> Task:
    """A task instance by name (`TASKS`) or the instance itself."""
    if isinstance(task, Task):
        return task
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {sorted(TASKS)}")
    return TASKS[task]()


__all__ = ["EVAL_SEEDS", "TASKS", "TRAIN_SEEDS", "Task", "controller_overrides", "is_eval_seed", "make_task"]
