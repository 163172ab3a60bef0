"""An action chunk as the controller receives it, and its validation and decoding.

`ActionChunkData` mirrors mof_msgs/ActionChunk without ROS: ``stamp`` (s, the time of the newest
observation the policy used), ``dt`` (s between actions), ``horizon``, ``action_dim``,
``channel_names``, ``actions`` (horizon × action_dim, row-major) and ``frame_id`` (the base frame
at ``stamp``). Action i is due at ``stamp + i·dt``.

`decode_chunk` checks everything a controller must not trust blindly and raises `ChunkRejected`
(a ValueError) naming the problem: non-finite numbers, a size that does not match horizon ×
action_dim, channel names that are no known layout (20-D ``ActionLayout.bimanual()`` or 23-D
``ActionLayout.real()`` with the head look-at point; the controller needs one gripper command per
hand, so the 30-D finger layout is refused), a bad dt, or rotation columns that name no rotation:
columns whose angle's sine |c¹×c²| / (|c¹||c²|) is below ``scheduler.min_rotation_column_sine``
(nearly parallel or zero columns: Gram-Schmidt would turn a tiny difference of them into a full
axis, and the wrist would spin toward it). Accepted columns are projected onto SO(3) with
Gram-Schmidt (policies emit slightly non-orthonormal columns): R = GS(c¹, c²).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mof_core import rotation
from mof_core.action_space import ActionLayout
from mof_core.control.config import SchedulerConfig

#: The layouts the controller executes, by their channel names.
SUPPORTED_LAYOUTS: tuple[ActionLayout, ...] = (ActionLayout.bimanual(1), ActionLayout.real())
_BY_NAMES = {layout.channel_names: layout for layout in SUPPORTED_LAYOUTS}
#: Frame ids a chunk's targets may be expressed in (the base frame).
BASE_FRAME_IDS: tuple[str, ...] = ("base", "")


class ChunkRejected(ValueError):
    """A chunk the controller refuses to execute; the message says why."""


@dataclass(frozen=True)
class ActionChunkData:
    """A received action chunk (see module docstring)."""

    stamp: float
    dt: float
    horizon: int
    action_dim: int
    channel_names: tuple[str, ...]
    actions: np.ndarray
    frame_id: str = "base"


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
    """Validate and decode; raises ChunkRejected naming the problem."""
    if not isinstance(chunk.stamp, float | int) or not math.isfinite(chunk.stamp):
        raise ChunkRejected(f"chunk stamp is not finite: {chunk.stamp!r}")
    if not isinstance(chunk.dt, float | int) or not math.isfinite(chunk.dt) or chunk.dt <= 0.0:
        raise ChunkRejected(f"chunk dt must be finite and > 0, got {chunk.dt!r}")
    if chunk.dt > config.max_action_dt_s:
        raise ChunkRejected(f"chunk dt {chunk.dt:g} s exceeds scheduler.max_action_dt_s {config.max_action_dt_s:g}")
    if chunk.frame_id not in BASE_FRAME_IDS:
        raise ChunkRejected(f"chunk frame_id {chunk.frame_id!r} is not the base frame {BASE_FRAME_IDS}")
    names = tuple(chunk.channel_names)
    layout = _BY_NAMES.get(names)
    if layout is None:
        raise ChunkRejected(
            f"unknown channel layout ({len(names)} channels: {list(names[:4])}…); expected the 20-D "
            "ActionLayout.bimanual() or the 23-D ActionLayout.real() channel names"
        )
    if chunk.action_dim != layout.dim:
        raise ChunkRejected(f"chunk action_dim {chunk.action_dim} does not match its {layout.dim} channel names")
    if not (2 <= chunk.horizon <= config.max_horizon):
        raise ChunkRejected(f"chunk horizon {chunk.horizon} outside [2, {config.max_horizon}]")
    actions = np.asarray(chunk.actions, dtype=float)
    expected = chunk.horizon * chunk.action_dim
    if actions.size != expected:
        raise ChunkRejected(
            f"chunk has {actions.size} action values, expected horizon×action_dim = "
            f"{chunk.horizon}×{chunk.action_dim} = {expected}"
        )
    actions = actions.reshape(chunk.horizon, chunk.action_dim)
    if not np.all(np.isfinite(actions)):
        rows, cols = np.nonzero(~np.isfinite(actions))
        raise ChunkRejected(f"chunk has non-finite actions (first at step {rows[0]}, channel {names[cols[0]]})")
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
    times = float(chunk.stamp) + float(chunk.dt) * np.arange(chunk.horizon)
    return DecodedChunk(float(chunk.stamp), times, positions, rotations, grippers, look_at)
