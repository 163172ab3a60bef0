"""The language of scripted plans: what a phase reads (a `WorldView`) and what it returns
(`Waypoint`s).

A task's plan is a list of phases; a phase is a function of a `WorldView` — the robot's base
pose, both tool centres and the task's objects, all in the odometry frame — that returns the
phase's waypoints, resolved from the objects' poses at the moment the phase starts
(DexMimicGen-style: waypoints are given in object frames and mapped to the world then). A phase
reads nothing else (no simulator state, no value hidden by the task's randomization), so the
same script runs from a `SimEnv` (which is a `WorldView`) or from an observation dict
(`ObservationView`), i.e. from what a policy sees.

Within a waypoint, targets follow a minimum-jerk profile s(τ) = 10τ³ − 15τ⁴ + 6τ⁵,
τ = elapsed/duration ∈ [0, 1].
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

#: The scripted plan's action period (s): waypoint durations are whole multiples of it.
ACTION_DT = 0.2
SIDES = ("left", "right")


class WorldView(Protocol):
    """What a scripted phase may read: poses in the odometry frame (4x4)."""

    def base_pose(self) -> np.ndarray: ...

    def ee_pose_world(self, side: str) -> np.ndarray: ...

    def object_pose(self, name: str) -> np.ndarray: ...


class ObservationView:
    """A `WorldView` of one observation dict: ``base_pose`` (odometry), ``ee_left``/``ee_right``
    and ``objects/<name>`` (base frame of that step), so T_odom_x = T_odom_base · T_base_x."""

    def __init__(self, obs: Mapping[str, np.ndarray]) -> None:
        for key in ("base_pose", "ee_left", "ee_right"):
            if key not in obs:
                raise ValueError(f"observation lacks {key!r}")
        self._obs = obs
        self._base = _checked_pose(obs["base_pose"], "base_pose")

    def base_pose(self) -> np.ndarray:
        return self._base.copy()

    def ee_pose_world(self, side: str) -> np.ndarray:
        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        return self._base @ _checked_pose(self._obs[f"ee_{side}"], f"ee_{side}")

    def object_pose(self, name: str) -> np.ndarray:
        key = f"objects/{name}"
        if key not in self._obs:
            known = sorted(k.removeprefix("objects/") for k in self._obs if k.startswith("objects/"))
            raise ValueError(f"observation has no object {name!r} (it has {known})")
        return self._base @ _checked_pose(self._obs[key], key)


def _checked_pose(value: np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be a finite 4x4 pose, got shape {arr.shape}")
    return arr


@dataclass(frozen=True)
class Waypoint:
    """One keyframe: where each tool centre should be (odometry frame) after ``duration`` s.

    ``left``/``right`` None holds that hand's previous target fixed in the (planned) base frame;
    ``gripper`` None keeps the previous commands; ``base_forward`` (m) drives the base straight
    ahead by that much over the waypoint, x_plan(s) = D·s, s the minimum-jerk profile."""

    duration: float
    left: np.ndarray | None = None
    right: np.ndarray | None = None
    gripper: tuple[float, float] | None = None
    base_forward: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.duration) and self.duration >= ACTION_DT - 1e-9):
            raise ValueError(f"Waypoint.duration must be >= {ACTION_DT} s, got {self.duration}")
        for name in SIDES:
            t = getattr(self, name)
            if t is not None and (np.shape(t) != (4, 4) or not np.all(np.isfinite(t))):
                raise ValueError(f"Waypoint.{name} must be a finite 4x4 pose")
        if not np.isfinite(self.base_forward):
            raise ValueError(f"Waypoint.base_forward must be finite, got {self.base_forward}")

    @property
    def steps(self) -> int:
        """Number of action steps the waypoint lasts (its duration rounded to ACTION_DT)."""
        return max(1, round(self.duration / ACTION_DT))


Phase = Callable[[WorldView], list[Waypoint]]


def hold_phase(duration: float, gripper: tuple[float, float] | None = None) -> Phase:
    """A phase that keeps both targets where they are for ``duration`` s."""

    def phase(view: WorldView) -> list[Waypoint]:
        return [Waypoint(duration, None, None, gripper)]

    return phase


def min_jerk(tau: float) -> float:
    """s(τ) = 10τ³ − 15τ⁴ + 6τ⁵, τ clipped to [0, 1]: s(0) = 0, s(1) = 1, zero rate and
    acceleration at both ends."""
    tau = float(np.clip(tau, 0.0, 1.0))
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


def planar_offset(forward: float) -> np.ndarray:
    """The transform of a straight drive by ``forward`` m along the base's x axis."""
    out = np.eye(4)
    out[0, 3] = forward
    return out
