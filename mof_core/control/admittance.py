"""Admittance of one wrist (issue item 3): the commanded pose yields to the measured wrench.

The offset (x, θ) of the commanded pose from the reference (filtered target) pose lives in the
reference frame's axes, one first-order system per axis (no virtual mass: the paper gives only
stiffness and damping)::

    D  ẋ + K  x = (1 + D k_f) (F − F_d)      translation ("translation_force" mode: the direct
                                              force-control gain k_f acts on translation only)
    D_r θ̇ + K_r θ = τ − τ_d                   rotation (θ a rotation vector)

F, τ are the measured external wrench (tool frame) rotated into the reference frame. With the
paper's values (F_d = 0, k_f = 0, K = 300, D = 7, K_r = 1, D_r = 0.2) a constant force F gives the
steady offset x = F/K with time constant D/K ≈ 23 ms, and a torque τ gives θ = τ/K_r.

Exact zero-order-hold discretization, stable for any dt:
    x ← x_ss + (x − x_ss) · exp(−K dt / D),   x_ss = (1 + D k_f)(F − F_d)/K   (same for θ).
The commanded pose is p = p_ref + R_ref x,  R = R_ref · Exp(θ); the norms of x and θ are clipped
to the configured maxima so a large reading never commands a large jump.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from mof_core.control.config import AdmittanceConfig


class Admittance:
    """One wrist's admittance state and update."""

    def __init__(self, config: AdmittanceConfig, dt: float) -> None:
        if not (np.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
        self.config = config
        stiffness = np.asarray(config.stiffness_translational + config.stiffness_rotational)
        damping = np.asarray(config.damping_translational + config.damping_rotational)
        force_gain = np.concatenate([config.force_gain, np.zeros(3)])  # translation only
        # Per axis [x y z | rx ry rz]: decay exp(−K dt / D) and steady-state gain (1 + D k_f)/K.
        self._decay = np.exp(-stiffness * dt / damping)
        self._gain = (1.0 + damping * force_gain) / stiffness
        self._desired = np.asarray(config.desired_wrench, dtype=float)
        self.offset = np.zeros(6)
        #: Views: translational offset x (3) and rotational offset θ (3), reference-frame axes.
        self.translation = self.offset[:3]
        self.rotation = self.offset[3:]
        self._rel = np.zeros((3, 3))
        self._ss = np.zeros(6)

    def reset(self) -> None:
        """Zero offset (when tracking (re)starts)."""
        self.offset[:] = 0.0

    def steady_state(self, force: np.ndarray, torque: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The offset (x, θ) a constant wrench (in the reference frame) settles to, before clipping."""
        ss = self._gain * (np.concatenate([force, torque]) - self._desired)
        return ss[:3], ss[3:]

    def update(self, force_ee: np.ndarray, torque_ee: np.ndarray, R_ee: np.ndarray, R_ref: np.ndarray) -> None:
        """One cycle with the wrench measured in the tool frame of the measured pose R_ee."""
        if not self.config.enabled:
            return
        np.matmul(R_ref.T, R_ee, out=self._rel)  # tool frame → reference frame
        ss = self._ss
        np.matmul(self._rel, force_ee, out=ss[:3])
        np.matmul(self._rel, torque_ee, out=ss[3:])
        ss -= self._desired
        ss *= self._gain
        # x ← x_ss + (x − x_ss) · exp(−K dt / D), all six axes at once
        offset = self.offset
        offset -= ss
        offset *= self._decay
        offset += ss
        self._clip()

    def _clip(self) -> None:
        x, limit = self.translation, self.config.max_offset_translation_m
        n2 = float(x @ x)
        if n2 > limit * limit:
            x *= limit / math.sqrt(n2)
        x, limit = self.rotation, self.config.max_offset_rotation_rad
        n2 = float(x @ x)
        if n2 > limit * limit:
            x *= limit / math.sqrt(n2)

    def apply(
        self, p_ref: np.ndarray, R_ref: np.ndarray, p_out: np.ndarray, R_out: np.ndarray
    ) -> None:
        """Commanded pose: p = p_ref + R_ref x, R = R_ref Exp(θ) (written into p_out, R_out)."""
        np.matmul(R_ref, self.translation, out=p_out)
        p_out += p_ref
        np.matmul(R_ref, pin.exp3(self.rotation), out=R_out)
