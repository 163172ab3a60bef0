"""Simulated tasks by name."""

from __future__ import annotations

from sim_bridge.tasks.base import EVAL_SEEDS, TRAIN_SEEDS, Task, is_eval_seed
from sim_bridge.tasks.lift_tray import LiftTray
from sim_bridge.tasks.pouring import Pouring
from sim_bridge.tasks.serving import Serving

TASKS: dict[str, type[Task]] = {LiftTray.name: LiftTray, Serving.name: Serving, Pouring.name: Pouring}

__all__ = ["EVAL_SEEDS", "TASKS", "TRAIN_SEEDS", "Task", "is_eval_seed"]
