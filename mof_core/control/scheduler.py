"""Chunk scheduling (issue item 1): a time-ordered queue of odom-frame targets.

Rules, for chunks of actions aᵢ due at tᵢ = stamp + i·dt:

* a chunk is accepted only if it is newer than every accepted chunk (stamp strictly increasing),
  not older than ``chunk_timeout_s``, not stamped more than ``future_tolerance_s`` ahead, and at
  least one of its actions is not yet in the past; otherwise it is refused (`ChunkRejected`) and
  the queue is left as it was;
* an accepted chunk replaces every queued action due at or after its own first time t₀ (actions
  before t₀ stay: they are the path from the past into the new chunk);
* actions in the past are dropped, except the newest one at or before ``now``, which is the start
  of the segment being interpolated, when a chunk is submitted (`drop_past`; the controller's
  cycle does not drop: it only samples, and `segment` walks on from the last cycle's segment, so
  a queue holds at most one chunk's actions and those kept before it).

`sample(now)` finds the segment [tᵢ, tᵢ₊₁] that holds ``now`` and the fraction s in it, and writes
the interpolated targets (see `interpolation`): positions linearly, rotations on SO(3) with the
segment's precomputed ω = Log(Rᵢᵀ Rᵢ₊₁). Before the first action the first target is held, after the
last one the last target.
"""

from __future__ import annotations

import numpy as np

from mof_core.control.chunk import ChunkRejected, DecodedChunk
from mof_core.control.config import SchedulerConfig
from mof_core.control.interpolation import segment_rotvecs, slerp

#: Length of the linear-channel row `TargetQueue.sample` fills.
VALUES = 11


class TargetQueue:
    """The queued odom-frame targets of both arms (index 0 = left, 1 = right)."""

    def __init__(self, config: SchedulerConfig) -> None:
        self.config = config
        self.times = np.zeros(0)
        self.positions = np.zeros((0, 2, 3))
        self.rotations = np.zeros((0, 2, 3, 3))
        self.omegas = np.zeros((0, 2, 3))
        self.grippers = np.zeros((0, 2))
        self.look_at = np.zeros((0, 3))
        self.has_look_at = False
        #: Stamp of the newest accepted chunk (-inf before the first).
        self.newest_stamp = -np.inf
        self._cursor = 0
        self._values = np.zeros((0, VALUES))
        self._deltas = np.zeros((0, VALUES))
        #: `addresses`, and the arrays they were taken from
        self._addresses: tuple[int, int, int, int | None] | None = None
        self._addresses_of: tuple[np.ndarray, ...] = (self._values, self._deltas, self.rotations, self.omegas)

    def __len__(self) -> int:
        return self.times.shape[0]

    def clear(self) -> None:
        """Forget every queued action (the newest stamp is kept: older chunks stay refused)."""
        newest = self.newest_stamp
        self.__init__(self.config)  # type: ignore[misc]
        self.newest_stamp = newest

    def check_timing(self, stamp: float, times: np.ndarray, now: float) -> None:
        """Refuse an out-of-order, stale, future or entirely past chunk (ChunkRejected)."""
        if stamp <= self.newest_stamp:
            raise ChunkRejected(
                f"out-of-order chunk: stamp {stamp:.3f} is not newer than the last accepted {self.newest_stamp:.3f}"
            )
        age = now - stamp
        if age > self.config.chunk_timeout_s:
            raise ChunkRejected(
                f"stale chunk: {age:.3f} s old (scheduler.chunk_timeout_s {self.config.chunk_timeout_s:g})"
            )
        if -age > self.config.future_tolerance_s:
            raise ChunkRejected(
                f"chunk stamped {-age:.3f} s in the future (scheduler.future_tolerance_s {self.config.future_tolerance_s:g})"
            )
        if times[-1] < now:
            raise ChunkRejected(f"stale chunk: all its actions are in the past (last due {now - times[-1]:.3f} s ago)")

    def submit(self, chunk: DecodedChunk, now: float) -> None:
        """Queue an anchored (odom-frame) chunk; raises ChunkRejected and changes nothing if refused."""
        self.check_timing(chunk.stamp, chunk.times, now)
        keep = self.times < chunk.times[0]
        self.times = np.concatenate([self.times[keep], chunk.times])
        self.positions = np.concatenate([self.positions[keep], chunk.positions])
        self.rotations = np.concatenate([self.rotations[keep], chunk.rotations])
        self.grippers = np.concatenate([self.grippers[keep], chunk.grippers])
        if chunk.look_at is not None:
            look = chunk.look_at
            self.has_look_at = True
        else:
            look = np.full((chunk.times.shape[0], 3), np.nan)
            self.has_look_at = False
        self.look_at = np.concatenate([self.look_at[keep], look])
        self.omegas = np.stack([segment_rotvecs(self.rotations[:, k]) for k in range(2)], axis=1)
        self.newest_stamp = chunk.stamp
        self._cursor = 0
        self._pack()
        self.drop_past(now)
        self.addresses()  # taken here, with the chunk (the cycle's sample only reads them)

    def _pack(self) -> None:
        """Rows [left p, right p, grippers, look-at] (N, VALUES) and their forward differences,
        so that `sample` interpolates every linear channel with one multiply-add."""
        n = self.times.shape[0]
        self._values = np.concatenate(
            [self.positions.reshape(n, 6), self.grippers.reshape(n, 2), self.look_at.reshape(n, 3)], axis=1
        )
        self._deltas = np.zeros_like(self._values)
        self._deltas[:-1] = np.diff(self._values, axis=0)

    def drop_past(self, now: float) -> None:
        """Drop actions before the newest one at or before ``now``."""
        n = self.times.shape[0]
        if n < 2 or self.times[1] > now:
            return  # nothing to drop (the common case: checked without a search)
        i = int(np.searchsorted(self.times, now, side="right")) - 1
        if i <= 0 or n == 0:
            return
        self.times = self.times[i:]
        self.positions = self.positions[i:]
        self.rotations = self.rotations[i:]
        self.omegas = self.omegas[i:]
        self.grippers = self.grippers[i:]
        self.look_at = self.look_at[i:]
        self._values = self._values[i:]
        self._deltas = self._deltas[i:]
        self._cursor = 0

    def segment(self, now: float) -> tuple[int, float]:
        """(i, s): ``now`` lies at fraction s ∈ [0, 1] of segment [tᵢ, tᵢ₊₁] (clamped at the ends)."""
        times = self.times
        n = times.shape[0]
        if n == 0:
            raise LookupError("no queued actions")
        if now <= times[0] or n == 1:
            return 0, 0.0
        if now >= times[-1]:
            return n - 2, 1.0
        i = self._cursor
        if i >= n - 1 or times[i] > now:
            i = 0
        while times[i + 1] <= now:  # time only moves forward: amortized O(1)
            i += 1
        self._cursor = i
        return i, (now - times[i]) / (times[i + 1] - times[i])

    def sample(self, now: float, values: np.ndarray, rotations: np.ndarray) -> None:
        """Interpolated targets at ``now``: ``values`` (VALUES,) = [left p (3), right p (3),
        grippers (2), look-at (3, NaN when the chunk has none)], ``rotations`` (2, 3, 3)."""
        i, s = self.segment(now)
        np.multiply(self._deltas[i], s, out=values)
        values += self._values[i]  # (1 − s) vᵢ + s vᵢ₊₁
        if self.times.shape[0] == 1:
            rotations[:] = self.rotations[0]
            return
        for k in range(2):
            slerp(self.rotations[i, k], self.omegas[i, k], s, out=rotations[k])

    def _is_addressed(self) -> bool:
        """Whether `addresses` were taken from the arrays the queue holds now."""
        of = self._addresses_of
        return (self._addresses is not None and of[0] is self._values and of[1] is self._deltas
                and of[2] is self.rotations and of[3] is self.omegas)  # fmt: skip

    def addresses(self) -> tuple[int, int, int, int | None]:
        """Where `sample` reads, for its C form (`native_cycle.NativeTargetChain.run_sampled`):
        the linear rows and their differences (N, VALUES), the rotations (N, 2, 3, 3) and the
        segments' rotation vectors (N − 1, 2, 3; None for a single action), all C-contiguous
        float64 (they are: concatenations and row slices of them). Taken again whenever one of
        the arrays is another object than when they were taken (a submit or a drop replaces
        them; `submit` takes them, after its drop, so that the cycle only reads them)."""
        if not self._is_addressed():
            arrays = (self._values, self._deltas, self.rotations, self.omegas)
            for a in arrays:
                if a.dtype != np.float64 or not a.flags["C_CONTIGUOUS"]:
                    raise ValueError("the queue's arrays must be C-contiguous float64 for the C sample")
            omegas = self.omegas.ctypes.data if self.omegas.shape[0] else None
            self._addresses = (self._values.ctypes.data, self._deltas.ctypes.data, self.rotations.ctypes.data, omegas)
            self._addresses_of = arrays
        assert self._addresses is not None
        return self._addresses

    def sample_parts(self, now: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`sample` split into (positions (2,3), rotations (2,3,3), grippers (2,), look-at (3,))."""
        values, rotations = np.zeros(VALUES), np.zeros((2, 3, 3))
        self.sample(now, values, rotations)
        return values[:6].reshape(2, 3), rotations, values[6:8], values[8:11]

    @property
    def last_time(self) -> float:
        return float(self.times[-1]) if self.times.shape[0] else -np.inf
