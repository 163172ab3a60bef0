"""A short history of base poses in the odometry frame, to anchor chunks at their stamp.

A chunk's targets are expressed in the base frame at its stamp t_s; the controller re-expresses
them in odom with the base pose at t_s, ᵒT_target = ᵒT_b(t_s) · ᵇT_target, so a target stays put
in the world while the base drives. `lookup` interpolates between the two poses around t_s
(position linearly, rotation on SO(3)); a stamp up to ``tolerance`` outside the stored span
takes the nearest pose, anything further raises LookupError.

`deviation_from_earliest` measures how far the stored poses stray from the earliest one, the
largest ‖pᵢ − p₀‖ and the largest angle of R₀ᵀRᵢ: zero for a base that stood still over the
stored span (the controller's test before it extrapolates the earliest pose back in time).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin


class OdomHistory:
    """Time-ordered base poses (4×4) with amortized O(1) append and O(log n) lookup."""

    def __init__(self, span_s: float, tolerance_s: float, max_rate_hz: float = 1000.0) -> None:
        if not (math.isfinite(span_s) and span_s > 0):
            raise ValueError(f"span_s must be finite and > 0, got {span_s!r}")
        self.span_s = float(span_s)
        self.tolerance_s = float(tolerance_s)
        self._capacity = max(int(span_s * max_rate_hz) + 2, 16)
        self._times = np.empty(2 * self._capacity)
        self._poses = np.empty((2 * self._capacity, 4, 4))
        self._start = 0
        self._end = 0

    def __len__(self) -> int:
        return self._end - self._start

    def clear(self) -> None:
        self._start = self._end = 0

    @property
    def latest_time(self) -> float:
        if self._end == self._start:
            raise LookupError("no odometry received yet")
        return float(self._times[self._end - 1])

    @property
    def earliest_time(self) -> float:
        if self._end == self._start:
            raise LookupError("no odometry received yet")
        return float(self._times[self._start])

    def earliest_pose(self) -> np.ndarray:
        if self._end == self._start:
            raise LookupError("no odometry received yet")
        return self._poses[self._start]

    def deviation_from_earliest(self) -> tuple[float, float]:
        """(metres, radians): the largest distance and rotation angle of a stored pose from the
        earliest one; (0, 0) for an empty history."""
        if self._end == self._start:
            return 0.0, 0.0
        poses = self._poses[self._start : self._end]
        first = poses[0]
        distance = float(np.max(np.linalg.norm(poses[:, :3, 3] - first[:3, 3], axis=1)))
        # angle of R₀ᵀRᵢ from its trace, clipped against rounding: cos θ = (tr − 1) / 2
        traces = np.einsum("ij,nij->n", first[:3, :3], poses[:, :3, :3])
        angle = float(np.max(np.arccos(np.clip((traces - 1.0) / 2.0, -1.0, 1.0))))
        return distance, angle

    def latest_pose(self) -> np.ndarray:
        if self._end == self._start:
            raise LookupError("no odometry received yet")
        return self._poses[self._end - 1]

    def append(self, t: float, pose: np.ndarray) -> None:
        """Add a pose; a time not after the newest one raises ValueError (out of order)."""
        if self._end > self._start and t <= self._times[self._end - 1]:
            raise ValueError(f"odometry stamp {t:.6f} is not after the newest one {self._times[self._end - 1]:.6f}")
        if self._end == 2 * self._capacity:  # compact: keep the newest `capacity - 1` entries
            keep = self._capacity - 1
            self._times[:keep] = self._times[self._end - keep : self._end]
            self._poses[:keep] = self._poses[self._end - keep : self._end]
            self._start, self._end = 0, keep
        self._times[self._end] = t
        self._poses[self._end] = pose
        self._end += 1
        # Drop what is older than the span (keep at least two entries to interpolate).
        horizon = t - self.span_s
        while self._end - self._start > 2 and self._times[self._start + 1] < horizon:
            self._start += 1

    def lookup(self, t: float) -> np.ndarray:
        """Base pose (4×4) at time t."""
        n = self._end - self._start
        if n == 0:
            raise LookupError("no odometry received yet")
        times = self._times[self._start : self._end]
        poses = self._poses[self._start : self._end]
        if t <= times[0]:
            if times[0] - t > self.tolerance_s:
                raise LookupError(f"no odometry at t={t:.3f}: the history starts at {times[0]:.3f}")
            return poses[0].copy()
        if t >= times[-1]:
            if t - times[-1] > self.tolerance_s:
                raise LookupError(f"no odometry at t={t:.3f}: the newest pose is from {times[-1]:.3f}")
            return poses[-1].copy()
        i = int(np.searchsorted(times, t, side="right")) - 1
        s = (t - times[i]) / (times[i + 1] - times[i])
        a, b = poses[i], poses[i + 1]
        out = np.eye(4)
        out[:3, 3] = a[:3, 3] + s * (b[:3, 3] - a[:3, 3])
        out[:3, :3] = a[:3, :3] @ pin.exp3(s * pin.log3(a[:3, :3].T @ b[:3, :3]))
        return out
