"""What a task changes in the controller's configuration, as ROS parameters of controller_node.

The one place of the rule; every way of running a task applies it: the in-process loop
(`sim_bridge.closed_loop.sim_controller_config`), `mof sim` (`mof_ros.sim_config.node_commands`)
and ``ros2 launch mof_ros sim.launch.py`` (launch/sim.launch.py).

- A fixed-base task (`Task.fixed_base`, lift_tray): the base stays put, so the controller drives
  only the upper body: ``ik.base_enabled = false`` (the QP bounds the base twist (v, ω) to 0).
"""

from __future__ import annotations

from typing import Any

from sim_bridge.tasks.base import Task


def controller_overrides(task: Task | type[Task]) -> dict[str, Any]:
    """ROS parameter name (controller_node, ``section.key``) → value that ``task`` sets on top of the
    controller's parameter files; empty for a task that needs none. By name: ``make_task(name)``."""
    if not (isinstance(task, Task) or (isinstance(task, type) and issubclass(task, Task))):
        raise ValueError(f"controller_overrides needs a Task (instance or class), got {task!r}")
    overrides: dict[str, Any] = {}
    if task.fixed_base:
        overrides["ik.base_enabled"] = False
    return overrides
