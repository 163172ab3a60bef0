"""A chunk planner as a policy `mof_core.policy_runner.PolicyRunner` runs (the scripted mode).

A *planner* is anything with ``reset()`` and ``plan(obs) -> (horizon, dim)`` absolute targets in
the base frame of ``obs`` (action i due at ``obs["time"] + i·dt``), where ``obs`` holds one
observation step, unbatched: ``ee_left``, ``ee_right`` (4, 4) in the base frame, ``base_pose``
(4, 4) in odometry, ``gripper`` (2,), ``objects/<name>`` (4, 4) in the base frame, ``time``
(seconds, the robot's clock). `sim_bridge.scripted_policy.ScriptedPolicy` is one.

`PlannerPolicy` gives it the surface a checkpoint's policy has for the runner (``layout``,
``config`` with horizon, n_obs_steps = 1, obs_keys, objects, action_dt; ``predict_action``), so a
planner's chunks go through the same observation history, staleness rules, replanning and
ActionChunk as a learned policy's. Its chunks have mode ``"scripted"`` and no router weights.

The planner keeps an episode state (its plan cursor). `reset_episode` resets it (called by
`PolicyRunner.plan` at the first plan after a `PolicyRunner.reset` or a clock rewind, on the
planning thread), and so does a clock that goes back (a simulator reset rewinds sim time): a plan
cursor from the previous episode must not steer the next one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from mof_core.action_space import ActionLayout
from mof_core.policy_runner import OBJECT_PREFIX, SCRIPTED_MODE, TIME_KEY

#: the keys of one observation step a planner reads (plus objects/<name>).
PLANNER_KEYS: tuple[str, ...] = ("ee_left", "ee_right", "gripper", "base_pose", TIME_KEY)


class ChunkPlanner(Protocol):
    def reset(self) -> None: ...

    def plan(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


@dataclass(frozen=True)
class PlannerConfig:
    """What `PolicyRunner` reads of a policy's config."""

    horizon: int
    action_dt: float
    objects: tuple[str, ...] = ()
    n_obs_steps: int = 1

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if not self.action_dt > 0:
            raise ValueError(f"action_dt must be > 0 s, got {self.action_dt}")
        if self.n_obs_steps != 1:
            raise ValueError(f"a planner reads the newest observation only: n_obs_steps must be 1, got {self.n_obs_steps}")

    @property
    def obs_keys(self) -> tuple[str, ...]:
        return PLANNER_KEYS + tuple(OBJECT_PREFIX + o for o in self.objects)


@dataclass(frozen=True)
class PlannerOutput:
    """A planned chunk (1, horizon, dim), mode "scripted", no router weights."""

    actions: np.ndarray
    router_weights: None = None
    expert_names: tuple[str, ...] = ()
    mode: str = SCRIPTED_MODE


class PlannerPolicy:
    """See the module docstring."""

    def __init__(self, planner: ChunkPlanner, layout: ActionLayout, horizon: int, action_dt: float,
                 objects: Sequence[str] = ()) -> None:
        self.planner = planner
        self.layout = layout
        self.config = PlannerConfig(int(horizon), float(action_dt), tuple(str(o) for o in objects))
        self._last_time: float | None = None

    def reset_episode(self) -> None:
        self.planner.reset()
        self._last_time = None

    def predict_action(self, obs: Mapping[str, Any]) -> PlannerOutput:
        """obs: the runner's batch of one window (1, 1, ...) per key → the planner's chunk."""
        step: dict[str, np.ndarray] = {}
        for key in self.config.obs_keys:
            if key not in obs:
                raise ValueError(f"observation is missing {key!r} (the planner uses {list(self.config.obs_keys)})")
            value = obs[key]
            value = value.detach().cpu().numpy() if hasattr(value, "detach") else np.asarray(value)
            step[key] = np.asarray(value[0, -1], dtype=np.float64)
        now = float(step[TIME_KEY])
        if self._last_time is not None and now < self._last_time:
            self.planner.reset()  # the clock went back: a new episode
        self._last_time = now
        actions = np.asarray(self.planner.plan(step), dtype=np.float64)
        shape = (self.config.horizon, self.layout.dim)
        if actions.shape != shape:
            raise ValueError(f"planner returned actions of shape {actions.shape}, expected {shape}")
        return PlannerOutput(actions=actions[None])
