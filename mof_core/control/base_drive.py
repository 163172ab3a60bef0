"""The differential-drive base: (v, ω) ↔ wheel rates ↔ the base body twist.

The base moves with a forward speed v (m/s) of the axle centre P along the base x axis and a yaw
rate ω (rad/s); it cannot slide sideways. With P = (Pₓ, P_y) in the base frame, the origin O of
the base frame moves with the body twist (linear in base axes, then angular)

    V_O = B [v, ω]ᵀ,   B = [[1, P_y], [0, −Pₓ], [0, 0], [0, 0], [0, 0], [0, 1]]

(V_O = v x̂ + ω ẑ × (O − P)). A point of the axle at lateral offset y moves forward at v − ω y, so
the right wheel (y = −s/2) at v + ω s/2 and the left one at v − ω s/2; a wheel joint turning at
θ̇ about its axis a moves its centre forward by σ r θ̇ with σ = (a × ẑ)·x̂ (rolling without slip),
hence

    θ̇_right = (v + ω s/2) / (σ_r r),   θ̇_left = (v − ω s/2) / (σ_l r).

On the RB-Y1 both wheel axes are −ŷ (σ = −1: a positive wheel rate drives backwards) and P lies
0.228 m ahead of the base origin; both are read off the model, not assumed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mof_core import robot_model


@dataclass(frozen=True)
class DifferentialDrive:
    """Geometry of the drive; ``wheel_signs`` = (σ_right, σ_left)."""

    wheel_radius: float
    wheel_separation: float
    axle_centre: tuple[float, float]
    wheel_signs: tuple[float, float]

    def __post_init__(self) -> None:
        if not (np.isfinite(self.wheel_radius) and self.wheel_radius > 0):
            raise ValueError(f"wheel_radius must be > 0, got {self.wheel_radius!r}")
        if not (np.isfinite(self.wheel_separation) and self.wheel_separation > 0):
            raise ValueError(f"wheel_separation must be > 0, got {self.wheel_separation!r}")
        if any(abs(abs(s) - 1.0) > 1e-6 for s in self.wheel_signs):
            raise ValueError(f"wheel_signs must be ±1, got {self.wheel_signs!r}")

    @classmethod
    def from_model(cls, model: object) -> DifferentialDrive:
        """Axle centre and wheel axis signs from a Pinocchio model (robot_model's wheel constants)."""
        import pinocchio as pin

        centres = []
        signs = []
        for name in robot_model.WHEEL_JOINTS:  # (right, left)
            jid = model.getJointId(name)  # type: ignore[attr-defined]
            if jid >= model.njoints:  # type: ignore[attr-defined]
                raise ValueError(f"wheel joint {name} not in the model")
            if model.names[model.parents[jid]] != robot_model.ROOT_JOINT:  # type: ignore[attr-defined]
                raise ValueError(f"wheel joint {name} is not attached to the base")
            placement = model.jointPlacements[jid]  # type: ignore[attr-defined]
            joint = model.joints[jid]  # type: ignore[attr-defined]
            # Axis in the base frame: the angular part of the joint's motion subspace, rotated.
            data = model.createData()  # type: ignore[attr-defined]
            q = pin.neutral(model)
            pin.computeJointJacobians(model, data, q)
            jac = pin.getJointJacobian(model, data, jid, pin.ReferenceFrame.LOCAL)
            axis_local = jac[3:, joint.idx_v]
            axis = placement.rotation @ axis_local
            axis = axis / np.linalg.norm(axis)
            sigma = float(np.cross(axis, [0.0, 0.0, 1.0])[0])
            if abs(abs(sigma) - 1.0) > 1e-6:
                raise ValueError(f"wheel joint {name} axis {axis} is not lateral")
            signs.append(float(np.sign(sigma)))
            centres.append(np.asarray(placement.translation, dtype=float))
        centre = 0.5 * (centres[0] + centres[1])
        return cls(
            wheel_radius=float(robot_model.WHEEL_RADIUS),
            wheel_separation=float(robot_model.WHEEL_SEPARATION),
            axle_centre=(float(centre[0]), float(centre[1])),
            wheel_signs=(signs[0], signs[1]),
        )

    @classmethod
    def rby1(cls) -> DifferentialDrive:
        """The RB-Y1's drive from `robot_model`'s constants, without loading a model."""
        return cls(
            wheel_radius=float(robot_model.WHEEL_RADIUS),
            wheel_separation=float(robot_model.WHEEL_SEPARATION),
            axle_centre=robot_model.WHEEL_AXLE_CENTRE,
            wheel_signs=robot_model.WHEEL_AXIS_SIGNS,
        )

    @property
    def twist_matrix(self) -> np.ndarray:
        """B (6×2): base body twist of the base origin from (v, ω)."""
        px, py = self.axle_centre
        B = np.zeros((6, 2))
        B[0, 0] = 1.0
        B[0, 1] = py
        B[1, 1] = -px
        B[5, 1] = 1.0
        return B

    @property
    def wheel_matrix(self) -> np.ndarray:
        """A (2×2): (θ̇_right, θ̇_left) = A [v, ω]."""
        r, half = self.wheel_radius, 0.5 * self.wheel_separation
        sr, sl = self.wheel_signs
        return np.array([[1.0 / (sr * r), half / (sr * r)], [1.0 / (sl * r), -half / (sl * r)]])

    def wheel_velocities(self, v: float, omega: float) -> tuple[float, float]:
        """(θ̇_right, θ̇_left) for a forward speed v and yaw rate ω."""
        w = self.wheel_matrix @ np.array([v, omega])
        return float(w[0]), float(w[1])

    def base_velocity(self, wheel_right: float, wheel_left: float) -> tuple[float, float]:
        """(v, ω) from the two wheel rates (inverse of `wheel_velocities`)."""
        vo = np.linalg.solve(self.wheel_matrix, np.array([wheel_right, wheel_left]))
        return float(vo[0]), float(vo[1])
