"""First-order low-pass filter on the commanded targets (issue item 2: 1 Hz).

Continuous form, cut-off f_c (time constant τ = 1/(2π f_c)):  ẏ = (u − y)/τ.
Exact discretization for an input held over one period dt (zero-order hold):

    y ← y + β (u − y),   β = 1 − exp(−dt/τ) = 1 − exp(−2π f_c dt),

so a step input reaches 1 − e⁻¹ ≈ 63 % after τ and the filter is stable for every dt.
On SO(3) the same update follows the geodesic: R ← R · Exp(β Log(Rᵀ U)), which keeps R a
rotation and reduces the angle to U by exactly the factor (1 − β) per cycle.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin


def smoothing_factor(cutoff_hz: float, dt: float) -> float:
    """β = 1 − exp(−2π f_c dt) ∈ (0, 1)."""
    if not (math.isfinite(cutoff_hz) and cutoff_hz > 0.0):
        raise ValueError(f"cutoff_hz must be a finite number > 0, got {cutoff_hz!r}")
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)


class PoseLowPass:
    """Low-pass of one pose target (position ∈ ℝ³, rotation ∈ SO(3)); state updated in place."""

    def __init__(self, cutoff_hz: float, dt: float) -> None:
        self.beta = smoothing_factor(cutoff_hz, dt)
        self.position = np.zeros(3)
        self.rotation = np.eye(3)
        self.initialized = False
        self._tmp = np.zeros((3, 3))

    def reset(self, position: np.ndarray, rotation: np.ndarray) -> None:
        """Start the filter at a pose (the measured one when tracking (re)starts: no jump)."""
        self.position[:] = position
        self.rotation[:] = rotation
        self.initialized = True

    def update(self, position: np.ndarray, rotation: np.ndarray) -> None:
        """One step towards the input pose; the first call (no reset) starts at the input."""
        if not self.initialized:
            self.reset(position, rotation)
            return
        beta = self.beta
        self.position += beta * (position - self.position)
        np.matmul(self.rotation.T, rotation, out=self._tmp)
        np.matmul(self.rotation, pin.exp3(beta * pin.log3(self._tmp)), out=self._tmp)
        self.rotation[:] = self._tmp


class VectorLowPass:
    """The same first-order filter on a vector (e.g. a look-at point)."""

    def __init__(self, cutoff_hz: float, dt: float, size: int) -> None:
        self.beta = smoothing_factor(cutoff_hz, dt)
        self.value = np.zeros(size)
        self.initialized = False

    def reset(self, value: np.ndarray) -> None:
        self.value[:] = value
        self.initialized = True

    def update(self, value: np.ndarray) -> None:
        if not self.initialized:
            self.reset(value)
            return
        self.value += self.beta * (value - self.value)
