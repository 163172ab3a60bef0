"""Latency compensation: carry a stale measurement forward to ``now`` with the controller's own commands.

A joint state stamped s reaches the controller's cycle at now > s (transport, the simulator's or
driver's publishing period, a loaded machine). Every command sent in between has moved the robot
since s, but the reading does not show it yet. Closing a proportional loop on the stale reading
(the IK's ``ee_gain`` per cycle) adds that age to the loop delay; with both hands on a tray (a
closed kinematic chain) the delay turns tracking noise into internal force: measured in
`sim_bridge.closed_loop` with 50 ms state + 50 ms command delay, the scripted lift_tray latched
the wrench guard at 1.3–6 kN with ``ee_gain`` 0.1–0.15 and succeeded without delay.

The prediction (a Smith predictor for an integrating plant; the joints and the base track their
velocity commands):

    q̂(now) = q(s) + Σ_{k : s − τ_c ≤ t_k < now} q̇_k · Δt

with t_k the cycle times of the commands q̇_k, Δt the control period and τ_c the command's own
transport latency (a command sent less than τ_c before s had not reached the robot at s).
The base integrates its body-frame command (v_x, v_y, ω) in the plane, oldest first (explicit
Euler, exact to O(ω Δt) per cycle):

    p ← p + R(θ) (v_x, v_y)_k Δt,  then  θ ← θ + ω_k Δt

In lockstep (s = now, τ_c = 0) the sum is empty and the measurement is used as it is. Only
commands younger than ``max_age`` are kept: an older reading is refused by the input timeouts
anyway. A hold commands zero velocity, so it adds nothing.
"""

from __future__ import annotations

import math

import numpy as np


class CommandHistory:
    """The last commands (joint velocities and the base's body-frame (v_x, v_y, ω)), by cycle time."""

    def __init__(self, n_joints: int, dt: float, max_age: float, command_latency: float = 0.0) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be > 0, got {dt!r}")
        if not (math.isfinite(max_age) and max_age >= 0):
            raise ValueError(f"max_age must be >= 0 s, got {max_age!r}")
        if not (math.isfinite(command_latency) and command_latency >= 0):
            raise ValueError(f"command_latency must be >= 0 s, got {command_latency!r}")
        self.dt = float(dt)
        self.command_latency = float(command_latency)
        size = math.ceil((max_age + command_latency) / dt) + 2
        self._times = np.full(size, -math.inf)
        self._joints = np.zeros((size, n_joints))
        self._base = np.zeros((size, 3))
        self._next = 0
        #: Time of the newest command kept (-inf: none): `pending` answers from it alone.
        self._newest = -math.inf
        #: Every command appended at or after the one before it (since the last `clear`): the ring,
        #: read from the newest entry backwards, is then in time order and `_since` walks it.
        self._ordered = True

    def clear(self) -> None:
        """Forget every command (the clock jumped back)."""
        self._times[:] = -math.inf
        self._joints[:] = 0.0
        self._base[:] = 0.0
        self._newest = -math.inf
        self._ordered = True

    def append(self, t: float, joint_velocity: np.ndarray, base_velocity: np.ndarray) -> None:
        """The command computed at cycle time ``t`` (held for one period Δt)."""
        i = self._next
        self._times[i] = t
        self._joints[i] = joint_velocity
        self._base[i] = base_velocity
        self._next = (i + 1) % len(self._times)
        if t > self._newest:
            self._newest = t
        elif t < self._newest:
            self._ordered = False

    def pending(self, stamp: float, now: float) -> bool:
        """False when no command lies in [stamp − τ_c, now), answered without a search: a reading
        at least as new as the newest command (lockstep, the common case) shows them all.
        (True may still find none.) Same bounds as `_since`, so False is exact."""
        return self._newest >= stamp - self.command_latency - 1e-9

    def _since(self, stamp: float, now: float) -> np.ndarray:
        """Indices of the commands sent in [stamp − τ_c, now), oldest first."""
        t = self._times
        lo, hi = stamp - self.command_latency - 1e-9, now - 1e-9
        if self._ordered:
            # Newest first until the first one older than the window (the ones before it are older
            # still; unused slots are -inf): a few entries instead of a scan and a sort of them all.
            n = len(t)
            i = self._next - 1 if self._next else n - 1
            picked: list[int] = []
            for _ in range(n):
                ti = float(t[i])
                if ti < lo:
                    break
                if ti < hi:
                    picked.append(i)
                i = i - 1 if i else n - 1
            picked.reverse()
            return np.array(picked, dtype=np.intp)
        idx = np.flatnonzero((t >= lo) & (t < hi))
        return idx[np.argsort(t[idx])]

    def joint_motion(self, stamp: float, now: float) -> np.ndarray:
        """Σ q̇_k Δt over the commands a reading stamped ``stamp`` does not show yet at ``now``."""
        if not self.pending(stamp, now):
            return np.zeros(self._joints.shape[1])
        idx = self._since(stamp, now)
        return self._joints[idx].sum(axis=0) * self.dt

    def base_motion(self, stamp: float, now: float, yaw: float) -> tuple[np.ndarray, float]:
        """(Δp (2,) in odom, Δθ) of the base since ``stamp``, starting from heading ``yaw``."""
        if not self.pending(stamp, now):
            return np.zeros(2), 0.0
        # Python floats: the same IEEE double operations as on numpy scalars, in the same order.
        dx = dy = 0.0
        theta = yaw
        dt = self.dt
        for vx, vy, w in self._base[self._since(stamp, now)].tolist():
            c, s = math.cos(theta), math.sin(theta)
            dx += (c * vx - s * vy) * dt
            dy += (s * vx + c * vy) * dt
            theta += w * dt
        return np.array([dx, dy]), theta - yaw
