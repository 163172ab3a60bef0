"""Pointing the head at a look-at point (23-D layout), outside the QP.

The head is a pan joint ``head_0`` (about z) then a tilt joint ``head_1`` (about y); the head
camera looks along the tilt link's x axis. For a point p (world frame):

    yaw*   = atan2(p₀,y, p₀,x),            p₀ = point in head_0's joint frame at zero angle,
    pitch* = atan2(−p₁,z, p₁,x),           p₁ = point in head_1's joint frame at zero angle,
                                                 after the pan by yaw*,

(a positive rotation about y turns x towards −z: looking down), both clipped to the joint
limits; then u = clip(k (q* − q), ±v_max). The camera's small offset from the tilt axis is
ignored (the aim is off by its angle, a few degrees at arm's length).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from mof_core import robot_model


class HeadPointer:
    """Proportional pan/tilt rate toward a point."""

    def __init__(self, model: pin.Model, gain: float) -> None:
        self.model = model
        self.gain = float(gain)
        pan, tilt = robot_model.HEAD_JOINTS
        self.pan = model.getJointId(pan)
        self.tilt = model.getJointId(tilt)
        if model.parents[self.tilt] != self.pan:
            raise ValueError(f"{tilt} must be the child of {pan}")
        self.idx_q = np.array([model.joints[self.pan].idx_q, model.joints[self.tilt].idx_q])
        self.q_min = model.lowerPositionLimit[self.idx_q].copy()
        self.q_max = model.upperPositionLimit[self.idx_q].copy()
        self.v_max = np.array([robot_model.JOINT_VELOCITY_LIMITS[n] for n in robot_model.HEAD_JOINTS])
        self._pan_placement = model.jointPlacements[self.pan]
        self._tilt_placement = model.jointPlacements[self.tilt]

    def angles(self, data: pin.Data, point: np.ndarray) -> np.ndarray:
        """(yaw*, pitch*) that aim the head at ``point`` (after forward kinematics in ``data``)."""
        frame0 = data.oMi[self.model.parents[self.pan]] * self._pan_placement
        p0 = frame0.actInv(point)
        yaw = math.atan2(p0[1], p0[0])
        c, s = math.cos(yaw), math.sin(yaw)
        p_pan = np.array([c * p0[0] + s * p0[1], -s * p0[0] + c * p0[1], p0[2]])  # Rz(yaw)ᵀ p0
        p1 = self._tilt_placement.actInv(p_pan)
        pitch = math.atan2(-p1[2], p1[0])
        return np.clip(np.array([yaw, pitch]), self.q_min, self.q_max)

    def velocity(self, data: pin.Data, q: np.ndarray, point: np.ndarray) -> np.ndarray:
        """Pan/tilt rates toward ``point``."""
        target = self.angles(data, point)
        return np.clip(self.gain * (target - q[self.idx_q]), -self.v_max, self.v_max)
