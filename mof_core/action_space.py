"""ActionLayout: which channels of an action vector are what.

An action step is a flat vector of ``dim`` channels. Each arm owns a 3-D position p, the first
two rotation columns c¹, c² (column-6D, see `mof_core.rotation`) and its gripper / finger
commands g; point channels (the head look-at point) are 3-D positions without orientation. The
frame operators of `mof_core.frames` act on p, c¹, c², and points, and pass g through.

Standard layouts (the order is part of the contract: the ActionChunk message and the episode
store carry it):

* ``ActionLayout.bimanual(gripper_dim=1)``, 20-D (sim): left p, left c¹, left c², right p,
  right c¹, right c², left gripper, right gripper.
* ``ActionLayout.bimanual(gripper_dim=6)``, 30-D: the same with 6 finger commands per hand.
* ``ActionLayout.real()``, 23-D (real robot): the 20-D layout then the head look-at point.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

_AXES = ("x", "y", "z")


def _span(s: slice) -> list[int]:
    return [int(s.start), int(s.stop)]


def _slice(v: Any, what: str) -> slice:
    if not (isinstance(v, list | tuple) and len(v) == 2 and all(isinstance(i, int) for i in v)):
        raise ValueError(f"{what} must be [start, stop] integers, got {v!r}")
    return slice(int(v[0]), int(v[1]))


@dataclass(frozen=True)
class ArmChannels:
    """Channel slices of one arm: position (3), rotation column 1 (3), column 2 (3), gripper (g ≥ 0)."""

    name: str
    position: slice
    rot_col1: slice
    rot_col2: slice
    gripper: slice

    def __hash__(self) -> int:  # slices are unhashable before Python 3.12
        spans = (self.position, self.rot_col1, self.rot_col2, self.gripper)
        return hash((self.name, *((s.start, s.stop) for s in spans)))

    @property
    def gripper_dim(self) -> int:
        return self.gripper.stop - self.gripper.start

    @property
    def rotation(self) -> tuple[slice, slice]:
        return (self.rot_col1, self.rot_col2)


@dataclass(frozen=True)
class PointChannels:
    """Channel slice of a 3-D point (no orientation), e.g. the head look-at point."""

    name: str
    position: slice

    def __hash__(self) -> int:
        return hash((self.name, self.position.start, self.position.stop))


@dataclass(frozen=True)
class ActionLayout:
    """The channel layout of one action step.

    Validated on construction: every vector slice is 3 wide, slices do not overlap, and together
    they cover exactly ``0..dim``. ``arms`` are in transform order: `mof_core.frames` takes one
    transform per arm (index i ↔ ``arms[i]``) and, when the layout has points, one more (the last)
    for all point channels.
    """

    arms: tuple[ArmChannels, ...]
    points: tuple[PointChannels, ...] = ()
    dim: int = field(default=-1)

    def __post_init__(self) -> None:
        if not self.arms:
            raise ValueError("ActionLayout needs at least one arm")
        names = [a.name for a in self.arms] + [p.name for p in self.points]
        if len(set(names)) != len(names):
            raise ValueError(f"ActionLayout arm/point names must be unique, got {names}")
        covered: list[tuple[int, int, str]] = []
        for arm in self.arms:
            for what, s in (("position", arm.position), ("rot_col1", arm.rot_col1), ("rot_col2", arm.rot_col2)):
                if s.stop - s.start != 3 or s.step not in (None, 1):
                    raise ValueError(f"ActionLayout: {arm.name}.{what} must be 3 channels wide, got {s}")
                covered.append((s.start, s.stop, f"{arm.name}.{what}"))
            if arm.gripper.stop < arm.gripper.start or arm.gripper.step not in (None, 1):
                raise ValueError(f"ActionLayout: {arm.name}.gripper is not a valid slice: {arm.gripper}")
            if arm.gripper_dim:
                covered.append((arm.gripper.start, arm.gripper.stop, f"{arm.name}.gripper"))
        for pt in self.points:
            if pt.position.stop - pt.position.start != 3 or pt.position.step not in (None, 1):
                raise ValueError(f"ActionLayout: point {pt.name} must be 3 channels wide, got {pt.position}")
            covered.append((pt.position.start, pt.position.stop, pt.name))
        covered.sort()
        pos = 0
        for start, stop, what in covered:
            if start != pos:
                raise ValueError(
                    f"ActionLayout: channels must tile 0..dim without gaps or overlap; {what} starts at "
                    f"{start}, expected {pos}"
                )
            pos = stop
        if self.dim == -1:
            object.__setattr__(self, "dim", pos)
        elif self.dim != pos:
            raise ValueError(f"ActionLayout: dim={self.dim} but the channels cover 0..{pos}")

    def __hash__(self) -> int:  # usable as a dict key / cache key (slices are unhashable before 3.12)
        return hash((self.arms, self.points, self.dim))

    # ------------------------------------------------------------------ standard layouts
    @classmethod
    def bimanual(cls, gripper_dim: int = 1) -> ActionLayout:
        """20-D (gripper_dim=1) or 30-D (gripper_dim=6) bimanual layout: left pose, right pose,
        then left and right gripper/finger commands."""
        if not isinstance(gripper_dim, int) or gripper_dim < 0:
            raise ValueError(f"gripper_dim must be a non-negative int, got {gripper_dim!r}")
        g0 = 18
        left = ArmChannels("left", slice(0, 3), slice(3, 6), slice(6, 9), slice(g0, g0 + gripper_dim))
        right = ArmChannels(
            "right", slice(9, 12), slice(12, 15), slice(15, 18), slice(g0 + gripper_dim, g0 + 2 * gripper_dim)
        )
        return cls(arms=(left, right))

    @classmethod
    def real(cls) -> ActionLayout:
        """23-D real-robot layout: the 20-D bimanual layout then the 3-D head look-at point."""
        base = cls.bimanual(1)
        return cls(arms=base.arms, points=(PointChannels("look_at", slice(20, 23)),))

    # ------------------------------------------------------------------ queries
    @property
    def n_arms(self) -> int:
        return len(self.arms)

    @property
    def n_transforms(self) -> int:
        """Number of 4×4 transforms `mof_core.frames` expects: one per arm, plus one for points."""
        return len(self.arms) + (1 if self.points else 0)

    @property
    def gripper_dim(self) -> int:
        """Gripper/finger channels per arm (the arms share one value in the standard layouts)."""
        return self.arms[0].gripper_dim

    def arm(self, name: str) -> ArmChannels:
        for a in self.arms:
            if a.name == name:
                return a
        raise KeyError(f"no arm named {name!r} in layout (arms: {[a.name for a in self.arms]})")

    @property
    def channel_names(self) -> tuple[str, ...]:
        """One name per channel, e.g. ``left.pos.x``, ``left.col1.y``, ``right.gripper``,
        ``left.finger3``, ``look_at.z``."""
        names = [""] * self.dim
        for arm in self.arms:
            for tag, s in (("pos", arm.position), ("col1", arm.rot_col1), ("col2", arm.rot_col2)):
                for k, ax in enumerate(_AXES):
                    names[s.start + k] = f"{arm.name}.{tag}.{ax}"
            if arm.gripper_dim == 1:
                names[arm.gripper.start] = f"{arm.name}.gripper"
            else:
                for k in range(arm.gripper_dim):
                    names[arm.gripper.start + k] = f"{arm.name}.finger{k}"
        for pt in self.points:
            for k, ax in enumerate(_AXES):
                names[pt.position.start + k] = f"{pt.name}.{ax}"
        return tuple(names)

    @property
    def vector_groups(self) -> tuple[tuple[slice, str, int], ...]:
        """Every 3-vector group the frame operators act on, as (slice, kind, transform index) with
        kind ``position`` (gets R p + t), ``rotation`` (gets R c) or ``point`` (gets R p + t)."""
        groups: list[tuple[slice, str, int]] = []
        for i, arm in enumerate(self.arms):
            groups.append((arm.position, "position", i))
            groups.append((arm.rot_col1, "rotation", i))
            groups.append((arm.rot_col2, "rotation", i))
        for pt in self.points:
            groups.append((pt.position, "point", self.n_arms))
        return tuple(groups)

    @property
    def point_slices(self) -> dict[str, slice]:
        """Name → slice of every point channel group (e.g. ``{"look_at": slice(20, 23)}``)."""
        return {p.name: p.position for p in self.points}

    @property
    def position_groups(self) -> tuple[slice, ...]:
        """Slices of all translational 3-vectors (arm positions, then points)."""
        return tuple(s for s, kind, _ in self.vector_groups if kind != "rotation")

    @property
    def gripper_channels(self) -> tuple[int, ...]:
        """Indices of all channels that frame changes pass through unchanged."""
        return tuple(i for arm in self.arms for i in range(arm.gripper.start, arm.gripper.stop))

    # ------------------------------------------------------------------ serialization
    def to_dict(self) -> dict[str, Any]:
        return {
            "dim": self.dim,
            "arms": [
                {
                    "name": a.name,
                    "position": _span(a.position),
                    "rot_col1": _span(a.rot_col1),
                    "rot_col2": _span(a.rot_col2),
                    "gripper": _span(a.gripper),
                }
                for a in self.arms
            ],
            "points": [{"name": p.name, "position": _span(p.position)} for p in self.points],
            "channel_names": list(self.channel_names),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ActionLayout:
        try:
            arms = tuple(
                ArmChannels(
                    str(a["name"]),
                    _slice(a["position"], "position"),
                    _slice(a["rot_col1"], "rot_col1"),
                    _slice(a["rot_col2"], "rot_col2"),
                    _slice(a["gripper"], "gripper"),
                )
                for a in d["arms"]
            )
            points = tuple(PointChannels(str(p["name"]), _slice(p["position"], "position")) for p in d.get("points", []))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"not an ActionLayout dict: missing or malformed {exc}") from exc
        layout = cls(arms=arms, points=points, dim=int(d.get("dim", -1)))
        names = d.get("channel_names")
        if names is not None and tuple(names) != layout.channel_names:
            raise ValueError(f"ActionLayout channel_names {names} do not match its slices {layout.channel_names}")
        return layout

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_json(cls, s: str) -> ActionLayout:
        return cls.from_dict(json.loads(s))

    @classmethod
    def from_channel_names(cls, names: list[str] | tuple[str, ...]) -> ActionLayout:
        """Recover a standard layout from its channel names (as stored in an episode store)."""
        names = tuple(names)
        for candidate in (cls.bimanual(1), cls.bimanual(6), cls.real()):
            if candidate.channel_names == names:
                return candidate
        raise ValueError(f"channel names match no known ActionLayout (20-D, 30-D, 23-D): {list(names)[:6]}…")
