"""The vocabulary of scripted demonstrations in the spirit of DexMimicGen, in one import.

A task's plan (`Task.phases`, the language in `sim_bridge.tasks.plan`: `Phase`, `Waypoint`,
`hold_phase`, `planar_offset`, minimum-jerk profiles) is served as action chunks by
`sim_bridge.scripted_policy.ScriptedPolicy`, and a demonstration is that policy executed by the
whole-body controller in `sim_bridge.closed_loop.ClosedLoop` (`mof demos`): there is no second
executor, so what is recorded is what the controller executed.

The action period ``ACTION_DT`` (0.2 s) is the episode store's; an action is the canonical 20-D
vector of two tool-centre targets and the grippers (`make_action`, `ActionLayout.bimanual()`).
"""

from __future__ import annotations

import numpy as np

from mof_core.action_space import ActionLayout
from mof_core.control.interpolation import interpolate_pose
from sim_bridge.scripted_policy import encode_action
from sim_bridge.tasks.plan import ACTION_DT, Phase, Waypoint, hold_phase, min_jerk, planar_offset

__all__ = [
    "ACTION_DT",
    "Phase",
    "Waypoint",
    "hold_phase",
    "interpolate_pose",
    "make_action",
    "min_jerk",
    "planar_offset",
]


def make_action(left: np.ndarray, right: np.ndarray, gripper: tuple[float, float]) -> np.ndarray:
    """The canonical 20-D action (`ActionLayout.bimanual()`) of two tool-centre targets."""
    return encode_action(ActionLayout.bimanual(), left, right, gripper)
