"""Wrench safety guard (issue item 5).

The guard latches as soon as a wrist reading exceeds ‖F‖ > F_max (120 N) or ‖τ‖ > τ_max
(12 N·m). The controller judges every reading as it arrives (`WholeBodyController.set_wrench`),
not only the newest one per cycle: a single sample of a 1 kHz sensor between in-limit ones
latches it. The next cycle and every later one command zero velocity and report ``latched``
with the side and the wrench that tripped it. Only `reset` releases it; the next reading still
over the limit latches it again.
"""

from __future__ import annotations

import math

import numpy as np

from mof_core.control.config import GuardConfig


class WrenchGuard:
    """Latching force/torque limit on both wrists."""

    def __init__(self, config: GuardConfig) -> None:
        self.config = config
        self.latched = False
        self.side = ""
        self.wrench = np.zeros(6)

    def check(self, side: str, force: np.ndarray, torque: np.ndarray) -> bool:
        """Latch on an over-limit reading of ``side``; returns whether the guard is latched.

        A non-finite reading is not judged here (the controller holds on it as bad input).
        """
        if self.latched:
            return True
        f = math.sqrt(float(force @ force))
        t = math.sqrt(float(torque @ torque))
        if f > self.config.force_limit_n or t > self.config.torque_limit_nm:
            self.latched = True
            self.side = side
            self.wrench[:3] = force
            self.wrench[3:] = torque
        return self.latched

    def reason(self) -> str:
        if not self.latched:
            return ""
        f = float(np.linalg.norm(self.wrench[:3]))
        t = float(np.linalg.norm(self.wrench[3:]))
        return (
            f"wrench guard latched on the {self.side} wrist: |force| {f:.1f} N (limit "
            f"{self.config.force_limit_n:g}), |torque| {t:.2f} N·m (limit {self.config.torque_limit_nm:g}); "
            "call /wbc/reset_guard"
        )

    def reset(self) -> None:
        self.latched = False
        self.side = ""
        self.wrench[:] = 0.0
