"""An action chunk: the one ROS-free representation, its validation, and its decoding.

`ActionChunkData` is mof_msgs/ActionChunk without ROS (`mof_ros.messages` only converts between
the two): ``stamp_ns`` (integer ns, exact as in ``builtin_interfaces/Time``: the time of the newest
observation the policy used; `ActionChunkData.stamp` is the same time in s), ``dt`` (s between
actions), ``actions`` (horizon × action_dim, float64, read-only), ``channel_names`` (one per
column) and ``frame_id`` (the base frame at the stamp). Action i is due at ``stamp + i·dt``.

Construction is the one validator: it raises `ValueError` naming the problem, and no invalid
chunk exists: a stamp that is no integer, a dt that is not finite and > 0, actions that are not a
non-empty 2-D array of finite numbers, channel names that are not distinct non-empty strings,
one per column, an empty frame_id. `ActionChunkData.from_flat` builds one from the message's
fields and also refuses a ``horizon`` / ``action_dim`` that disagree with the flat values or the
names.

`decode_chunk` then checks what this controller can execute and raises `ChunkRejected` (a
ValueError) naming the problem: channel names that are no known layout (20-D
``ActionLayout.bimanual()`` or 23-D ``ActionLayout.real()`` with the head look-at point; the
controller needs one gripper command per hand, so the 30-D finger layout is refused), a horizon
outside [2, max_horizon], a dt above max_action_dt_s, a frame that is not the base, gripper
commands or targets out of range, or rotation columns that name no rotation: columns whose angle's
sine |c¹×c²| / (|c¹||c²|) is below ``scheduler.min_rotation_column_sine`` (nearly parallel or zero
columns: Gram-Schmidt would turn a tiny difference of them into a full axis, and the wrist would
spin toward it). Accepted columns are projected onto SO(3) with Gram-Schmidt (policies emit
slightly non-orthonormal columns): R = GS(c¹, c²).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mof_core import rotation
from mof_core.action_space import ActionLayout
from mof_core.control.config import SchedulerConfig

#: The layouts the controller executes, by their channel names.
SUPPORTED_LAYOUTS: tuple[ActionLayout, ...] = (ActionLayout.bimanual(1), ActionLayout.real())
_BY_NAMES = {layout.channel_names: layout for layout in SUPPORTED_LAYOUTS}
#: Frame ids a chunk's targets may be expressed in (the base frame).
BASE_FRAME_IDS: tuple[str, ...] = ("base",)
_NS_PER_S = 1_000_000_000


def ns_to_seconds(stamp_ns: int) -> float:
    """Integer ns → s, correctly rounded (ns / 10⁹, not ns · 1e-9, which is not): a time given in s
    with at most 9 decimals (0.3) survives s → ns → s exactly. controller_node converts every
    sensor stamp with it too, so a chunk stamped at a sample's ns lands on that sample's float time."""
    return stamp_ns / _NS_PER_S


class ChunkRejected(ValueError):
    """A chunk the controller refuses to execute; the message says why."""


def _is_integer(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


@dataclass(frozen=True, eq=False)
class ActionChunkData:
    """One action chunk, valid by construction (see the module docstring).

    Two chunks are equal when every field is (the actions bitwise): a redelivery of the same chunk.
    """

    stamp_ns: int
    dt: float
    actions: np.ndarray
    channel_names: tuple[str, ...]
    frame_id: str = "base"

    def __post_init__(self) -> None:
        if not _is_integer(self.stamp_ns):
            raise ValueError(f"chunk stamp_ns must be an integer number of nanoseconds, got {self.stamp_ns!r}")
        dt = self.dt
        if isinstance(dt, bool) or not isinstance(dt, float | int | np.floating | np.integer) or not (
            math.isfinite(dt) and dt > 0.0
        ):
            raise ValueError(f"chunk dt must be a positive finite number of seconds, got {dt!r}")
        try:
            actions = np.array(self.actions, dtype=np.float64)  # a copy: the caller's array may change
        except (TypeError, ValueError) as exc:
            raise ValueError(f"chunk actions must be numbers: {exc}") from None
        if actions.ndim != 2 or actions.shape[0] < 1 or actions.shape[1] < 1:
            raise ValueError(f"chunk actions must be (horizon >= 1, action_dim >= 1), got shape {actions.shape}")
        names = self.channel_names
        if isinstance(names, str) or not all(isinstance(n, str) and n for n in names):
            raise ValueError(f"chunk channel_names must be non-empty strings, got {names!r}")
        names = tuple(names)
        if len(names) != actions.shape[1]:
            raise ValueError(f"chunk channel_names has {len(names)} names but actions has {actions.shape[1]} channels")
        if len(set(names)) != len(names):
            repeated = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"chunk channel_names contains duplicates: {repeated}")
        if not np.all(np.isfinite(actions)):
            rows, cols = np.nonzero(~np.isfinite(actions))
            raise ValueError(f"chunk has non-finite actions (first at step {rows[0]}, channel {names[cols[0]]})")
        if not isinstance(self.frame_id, str) or not self.frame_id:
            raise ValueError(
                f"chunk frame_id (an ActionChunk's header.frame_id) must name the frame of the actions, got {self.frame_id!r}"
            )
        actions.setflags(write=False)  # frozen means frozen: no one can make a checked chunk invalid
        object.__setattr__(self, "stamp_ns", int(self.stamp_ns))
        object.__setattr__(self, "dt", float(dt))
        object.__setattr__(self, "actions", actions)
        object.__setattr__(self, "channel_names", names)

    @classmethod
    def from_flat(
        cls,
        stamp_ns: int,
        dt: float,
        horizon: int,
        action_dim: int,
        channel_names: Sequence[str],
        values: Sequence[float] | np.ndarray,
        frame_id: str,
    ) -> ActionChunkData:
        """From mof_msgs/ActionChunk's fields: ``values`` is horizon × action_dim, row-major."""
        if not (_is_integer(horizon) and _is_integer(action_dim) and horizon >= 1 and action_dim >= 1):
            raise ValueError(f"chunk horizon and action_dim must be integers >= 1, got {horizon!r}, {action_dim!r}")
        try:
            flat = np.asarray(values, dtype=np.float64).ravel()
        except (TypeError, ValueError) as exc:
            raise ValueError(f"chunk actions must be numbers: {exc}") from None
        if flat.size != horizon * action_dim:
            raise ValueError(
                f"chunk actions has {flat.size} values, expected horizon*action_dim = {horizon}*{action_dim} = "
                f"{horizon * action_dim}"
            )
        if len(channel_names) != action_dim:
            raise ValueError(f"chunk action_dim {action_dim} does not match its {len(channel_names)} channel_names")
        return cls(stamp_ns, dt, flat.reshape(int(horizon), int(action_dim)), tuple(channel_names), frame_id)

    @property
    def stamp(self) -> float:
        """The stamp in s (`ns_to_seconds`)."""
        return ns_to_seconds(self.stamp_ns)

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[0])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    def due_times_ns(self) -> np.ndarray:
        """Time (ns) each action is due: ``stamp + i·dt``, rounded to the ns."""
        return self.stamp_ns + np.round(np.arange(self.horizon) * self.dt * _NS_PER_S).astype(np.int64)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ActionChunkData):
            return NotImplemented
        return (
            self.stamp_ns == other.stamp_ns
            and self.dt == other.dt
            and self.channel_names == other.channel_names
            and self.frame_id == other.frame_id
            and np.array_equal(self.actions, other.actions)
        )

    __hash__ = None  # type: ignore[assignment]  # equal by value, mutable-typed field: not hashable


@dataclass(frozen=True)
class DecodedChunk:
    """Targets of one chunk in the base frame at ``stamp``; arm index 0 = left, 1 = right."""

    stamp: float
    times: np.ndarray  # (H,) absolute times stamp + i·dt
    positions: np.ndarray  # (H, 2, 3)
    rotations: np.ndarray  # (H, 2, 3, 3), in SO(3)
    grippers: np.ndarray  # (H, 2) in [0, 1] (left, right)
    look_at: np.ndarray | None  # (H, 3) or None


def decode_chunk(chunk: ActionChunkData, config: SchedulerConfig) -> DecodedChunk:
    """Check that this controller can execute ``chunk`` and decode it; raises ChunkRejected
    naming the problem (``chunk`` itself is valid by construction)."""
    if chunk.dt > config.max_action_dt_s:
        raise ChunkRejected(f"chunk dt {chunk.dt:g} s exceeds scheduler.max_action_dt_s {config.max_action_dt_s:g}")
    if chunk.frame_id not in BASE_FRAME_IDS:
        raise ChunkRejected(f"chunk frame_id {chunk.frame_id!r} is not the base frame {BASE_FRAME_IDS}")
    names = chunk.channel_names
    layout = _BY_NAMES.get(names)
    if layout is None:
        raise ChunkRejected(
            f"unknown channel layout ({len(names)} channels: {list(names[:4])}…); expected the 20-D "
            "ActionLayout.bimanual() or the 23-D ActionLayout.real() channel names"
        )
    if not (2 <= chunk.horizon <= config.max_horizon):
        raise ChunkRejected(f"chunk horizon {chunk.horizon} outside [2, {config.max_horizon}]")
    actions = chunk.actions
    positions = np.empty((chunk.horizon, 2, 3))
    rotations = np.empty((chunk.horizon, 2, 3, 3))
    grippers = np.empty((chunk.horizon, 2))
    for k, side in enumerate(("left", "right")):
        arm = layout.arm(side)
        positions[:, k] = actions[:, arm.position]
        c1, c2 = actions[:, arm.rot_col1], actions[:, arm.rot_col2]
        norms = np.linalg.norm(c1, axis=-1) * np.linalg.norm(c2, axis=-1)
        cross = np.linalg.norm(np.cross(c1, c2), axis=-1)
        sine = np.divide(cross, norms, out=np.zeros_like(cross), where=norms > 0.0)
        if float(sine.min()) < config.min_rotation_column_sine:
            i = int(sine.argmin())
            raise ChunkRejected(
                f"chunk {side} rotation columns are nearly parallel at step {i} (|c1×c2|/(|c1||c2|) = "
                f"{sine[i]:.1e} < scheduler.min_rotation_column_sine {config.min_rotation_column_sine:g})"
            )
        try:
            rotations[:, k] = rotation.gram_schmidt(actions[:, arm.rot_col1], actions[:, arm.rot_col2])
        except ValueError as exc:
            raise ChunkRejected(f"chunk {side} rotation columns name no rotation: {exc}") from exc
        grippers[:, k] = actions[:, arm.gripper.start]
    tol = config.gripper_tolerance
    if np.any(grippers < -tol) or np.any(grippers > 1.0 + tol):
        raise ChunkRejected(
            f"chunk gripper commands outside [0, 1] by more than scheduler.gripper_tolerance {tol:g} "
            f"(min {grippers.min():.3f}, max {grippers.max():.3f})"
        )
    reach = float(np.linalg.norm(positions, axis=-1).max())
    if reach > config.max_target_distance_m:
        raise ChunkRejected(
            f"chunk target {reach:.2f} m from the base exceeds scheduler.max_target_distance_m "
            f"{config.max_target_distance_m:g}"
        )
    np.clip(grippers, 0.0, 1.0, out=grippers)
    look_at = None
    if layout.points:
        look_at = actions[:, layout.points[0].position].copy()
        if float(np.linalg.norm(look_at, axis=-1).max()) > config.max_target_distance_m:
            raise ChunkRejected(
                f"chunk look-at point further than scheduler.max_target_distance_m {config.max_target_distance_m:g}"
            )
    times = chunk.stamp + chunk.dt * np.arange(chunk.horizon)
    return DecodedChunk(chunk.stamp, times, positions, rotations, grippers, look_at)
