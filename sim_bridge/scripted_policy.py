"""ScriptedPolicy: a task's scripted demonstrator as a chunk policy that sees only observations.

    policy = ScriptedPolicy("serving", horizon=16, action_dt=0.2)
    policy.reset()
    actions = policy.plan(obs)      # (16, 20): action i = targets for obs["time"] + i·dt

It plans exactly what a learned policy would send: absolute tool-centre targets and gripper
commands in the canonical 20-D layout (`ActionLayout.bimanual()`), expressed in the base frame of
``obs``, action i the target for t + i·dt. It reads nothing but the observation (``base_pose``,
``ee_left``/``ee_right``, ``objects/<name>``, ``time``), through an `ObservationView`.

The plan cursor (`ScriptCursor`) keeps the script's timeline in the odometry frame: entry j is
the target for t₀ + j·dt, t₀ the time of the first call after `reset`; entry 0 is where the
hands are then. A phase is resolved once, from the view of the observation at hand, at the
first call at or after the step it starts on (so a phase starts on its own step whatever the
replanning period, and its targets come from the live state); later phases the horizon reaches
into are previewed (`PreviewView`: the base and hands where the plan puts them when the phase
starts, the objects where they are seen now) and resolved again when they really start. Within a
waypoint the targets follow its minimum-jerk profile s(τ) (`sim_bridge.tasks.plan`); a hand
without a goal stays fixed in the planned base frame, B_plan(s) = B₀ · Trans_x(D·s) for a
waypoint that drives D m, so during a drive the held targets move with the planned base and a
whole-body IK must drive the base to follow them. Between entries (a call off the dt grid) the
targets are interpolated by `mof_core.control.interpolation.interpolate_pose`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from mof_core.action_space import ActionLayout
from mof_core.control.interpolation import interpolate_pose
from sim_bridge.tasks import make_task
from sim_bridge.tasks.base import Task, invert_pose
from sim_bridge.tasks.plan import (
    ACTION_DT,
    SIDES,
    ObservationView,
    Phase,
    Waypoint,
    WorldView,
    min_jerk,
    planar_offset,
)


@dataclass(frozen=True)
class PlannedTarget:
    """One entry of the script's timeline (odometry frame): the tool-centre targets, the gripper
    commands of the segment that ends here, and where the plan puts the base."""

    left: np.ndarray
    right: np.ndarray
    gripper: tuple[float, float]
    base: np.ndarray

    def pose(self, side: str) -> np.ndarray:
        return self.left if side == "left" else self.right


def expand_waypoints(waypoints: list[Waypoint], start: PlannedTarget) -> list[PlannedTarget]:
    """The entries at steps 1..n of a phase that starts at ``start`` (entry 0, not returned).

    Step k of a waypoint of n steps is at s = min_jerk(k/n): a goal is approached along
    `interpolate_pose` from the waypoint's start target; a hand without a goal keeps its start
    target in the planned base frame, B_plan(s) = B₀ · Trans_x(D·s)."""
    out: list[PlannedTarget] = []
    prev = start
    for wp in waypoints:
        n = wp.steps
        base0 = prev.base
        in_base = {side: invert_pose(base0) @ prev.pose(side) for side in SIDES}
        goal = {"left": wp.left, "right": wp.right}
        grip = prev.gripper if wp.gripper is None else (float(wp.gripper[0]), float(wp.gripper[1]))
        first = prev
        for k in range(1, n + 1):
            s = min_jerk(k / n)
            base = base0 @ planar_offset(wp.base_forward * s)
            targets = {}
            for side in SIDES:
                g = goal[side]
                targets[side] = base @ in_base[side] if g is None else interpolate_pose(first.pose(side), g, s)
            out.append(PlannedTarget(targets["left"], targets["right"], grip, base))
        prev = out[-1]
    return out


class PreviewView:
    """The state a not-yet-started phase is previewed from: the base and the hands where the plan
    puts them when it starts (``at``), the objects where ``view`` sees them now."""

    def __init__(self, view: WorldView, at: PlannedTarget) -> None:
        self._view = view
        self._at = at

    def base_pose(self) -> np.ndarray:
        return self._at.base.copy()

    def ee_pose_world(self, side: str) -> np.ndarray:
        return self._at.pose(side).copy()

    def object_pose(self, name: str) -> np.ndarray:
        return self._view.object_pose(name)


class ScriptCursor:
    """A task's scripted plan unrolled on the action grid, phase by phase, from live views."""

    def __init__(self, task: Task) -> None:
        self.task = task
        self._phases: list[Phase] = []
        self._entries: list[PlannedTarget] = []
        self._next = 0

    def start(self, view: WorldView, gripper: tuple[float, float] | None = None) -> None:
        """A new episode's plan; entry 0 is where the hands are in ``view``."""
        g = self.task.initial_gripper if gripper is None else gripper
        self._phases = self.task.phases()
        self._entries = [
            PlannedTarget(view.ee_pose_world("left"), view.ee_pose_world("right"), (float(g[0]), float(g[1])), view.base_pose())
        ]
        self._next = 0

    def finished(self, step: float) -> bool:
        """Whether every phase is resolved and ``step`` is at or past the plan's last entry."""
        return self._next >= len(self._phases) and step >= len(self._entries) - 1

    def _resolve_started(self, view: WorldView, step: float) -> None:
        # A phase starts on the last resolved entry; it has started once `step` reaches it.
        while self._next < len(self._phases) and step >= len(self._entries) - 1:
            waypoints = self._phases[self._next](view)
            self._next += 1
            self._entries.extend(expand_waypoints(waypoints, self._entries[-1]))

    def entries(self, view: WorldView, step: float, count: int) -> list[PlannedTarget]:
        """Entries floor(step) .. floor(step) + count (count + 1 of them): the phases started by
        ``step`` resolved for good, later ones previewed from ``view``, the end held."""
        if not self._entries:
            raise RuntimeError("ScriptCursor.entries before start()")
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        self._resolve_started(view, step)
        first = int(np.floor(step))
        need = first + count + 1
        entries = self._entries
        preview = self._next
        if len(entries) < need and preview < len(self._phases):
            entries = list(entries)
            while len(entries) < need and preview < len(self._phases):
                ahead = PreviewView(view, entries[-1])
                entries.extend(expand_waypoints(self._phases[preview](ahead), entries[-1]))
                preview += 1
        return [entries[min(j, len(entries) - 1)] for j in range(first, need)]

    def targets(self, view: WorldView, step: float, count: int) -> list[PlannedTarget]:
        """Targets at steps step, step + 1, …, step + count − 1 (odometry frame), each with the
        gripper commands that hold from it on (those of the segment that starts there)."""
        rows = self.entries(view, step, count + 1)
        frac = step - np.floor(step)
        out = []
        for i in range(count):
            a, b, c = rows[i], rows[i + 1], rows[i + 2]
            if frac == 0.0:
                out.append(PlannedTarget(a.left, a.right, b.gripper, a.base))
            else:
                out.append(
                    PlannedTarget(
                        interpolate_pose(a.left, b.left, frac), interpolate_pose(a.right, b.right, frac),
                        c.gripper if frac > 0.5 else b.gripper, interpolate_pose(a.base, b.base, frac),
                    )
                )  # fmt: skip
        return out


def encode_action(layout: ActionLayout, left: np.ndarray, right: np.ndarray, gripper: tuple[float, float]) -> np.ndarray:
    """One action vector of ``layout`` from the two 4x4 tool-centre targets and the grippers:
    per arm p, c¹, c² (the first two rotation columns) and g."""
    out = np.zeros(layout.dim)
    for side, target, g in (("left", left, gripper[0]), ("right", right, gripper[1])):
        arm = layout.arm(side)
        out[arm.position] = target[:3, 3]
        out[arm.rot_col1] = target[:3, 0]
        out[arm.rot_col2] = target[:3, 1]
        out[arm.gripper] = g
    return out


class ScriptedPolicy:
    """A task's scripted plan served as action chunks from observations (see the module doc)."""

    def __init__(self, task: str | Task, horizon: int = 16, action_dt: float = 0.2) -> None:
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon!r}")
        if abs(action_dt - ACTION_DT) > 1e-9:
            # The scripts' waypoints are whole multiples of ACTION_DT.
            raise ValueError(f"action_dt must be the scripts' {ACTION_DT} s, got {action_dt}")
        self.task = make_task(task)
        self.horizon = horizon
        self.action_dt = float(action_dt)
        self.layout = ActionLayout.bimanual()
        self.cursor = ScriptCursor(self.task)
        self._t0: float | None = None

    def reset(self) -> None:
        """Forget the episode: the next `plan` call starts the script from its observation."""
        self._t0 = None
        self.cursor = ScriptCursor(self.task)

    def step_of(self, time: float) -> float:
        """The plan step (in action periods since the first call after reset) of ``time``."""
        if self._t0 is None:
            raise RuntimeError("ScriptedPolicy.step_of before the first plan()")
        return (time - self._t0) / self.action_dt

    def finished(self, obs: Mapping[str, np.ndarray]) -> bool:
        """Whether the script has ended by ``obs["time"]`` (False before the first plan)."""
        # Snapped onto the grid as in `plan`: sim time summed over physics steps drifts below
        # the plan's last step (44.9999992 for 45), which would run one step past the script.
        return self._t0 is not None and self.cursor.finished(round(self.step_of(float(obs["time"])), 6))

    def plan(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """(horizon, 20) actions in the base frame of ``obs``: action i = the target for
        obs["time"] + i·dt, T_base = T_odom_base⁻¹ · T_odom_target."""
        if "time" not in obs:
            raise ValueError("observation lacks 'time'")
        view = ObservationView(obs)
        time = float(np.asarray(obs["time"]))
        if not np.isfinite(time):
            raise ValueError(f"observation time must be finite, got {time}")
        if self._t0 is None:
            self.cursor.start(view)
            self._t0 = time
        step = self.step_of(time)
        if step < -1e-6:
            raise ValueError(f"observation time {time} is before the episode's first plan ({self._t0}); call reset()")
        step = max(0.0, round(step, 6))  # snap float noise onto the grid
        base_inv = invert_pose(view.base_pose())
        rows = [
            encode_action(self.layout, base_inv @ t.left, base_inv @ t.right, t.gripper)
            for t in self.cursor.targets(view, step, self.horizon)
        ]
        return np.array(rows)
