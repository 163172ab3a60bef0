"""Interpolation of 5 Hz pose targets to the 100 Hz control rate (issue item 2).

Between two consecutive actions a (time t₀) and b (time t₁ = t₀ + dt) of a chunk, at time t with
s = (t − t₀)/(t₁ − t₀) ∈ [0, 1]:

    p(s) = (1 − s) p_a + s p_b                        (positions: straight line)
    R(s) = R_a · Exp(s · Log(R_aᵀ R_b))               (rotations: the SO(3) geodesic, slerp)

so R(0) = R_a, R(1) = R_b, R(s) ∈ SO(3) for every s, and the angle from R_a grows linearly in s.
`segment_rotvecs` precomputes ω = Log(R_aᵀ R_b) for every segment once per chunk, which leaves
one Exp per control cycle.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin


def segment_rotvecs(rotations: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations → (N−1, 3) rotation vectors ωᵢ = Log(Rᵢᵀ Rᵢ₊₁) (body frame of Rᵢ)."""
    rotations = np.asarray(rotations, dtype=float)
    if rotations.ndim != 3 or rotations.shape[1:] != (3, 3):
        raise ValueError(f"rotations must have shape (N, 3, 3), got {rotations.shape}")
    out = np.zeros((max(rotations.shape[0] - 1, 0), 3))
    for i in range(out.shape[0]):
        out[i] = pin.log3(rotations[i].T @ rotations[i + 1])
    return out


def lerp(a: np.ndarray, b: np.ndarray, s: float, out: np.ndarray | None = None) -> np.ndarray:
    """(1 − s) a + s b, written into ``out`` when given."""
    if out is None:
        return a + s * (b - a)
    np.subtract(b, a, out=out)
    out *= s
    out += a
    return out


def slerp(Ra: np.ndarray, omega: np.ndarray, s: float, out: np.ndarray | None = None) -> np.ndarray:
    """R_a · Exp(s ω): the point at fraction s of the geodesic from R_a with ω = Log(R_aᵀ R_b)."""
    step = pin.exp3(s * omega)
    if out is None:
        return Ra @ step
    np.matmul(Ra, step, out=out)
    return out


def slerp_matrices(Ra: np.ndarray, Rb: np.ndarray, s: float) -> np.ndarray:
    """Convenience form of `slerp` taking both end rotations."""
    return slerp(Ra, pin.log3(Ra.T @ Rb), s)


def interpolate_pose(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """The 4x4 pose at fraction s from ``a`` to ``b``: position by `lerp`, rotation by `slerp`
    (SE(3) split as R³ × SO(3), as the scheduler interpolates chunk actions)."""
    out = np.eye(4)
    out[:3, 3] = lerp(a[:3, 3], b[:3, 3], s)
    out[:3, :3] = slerp_matrices(a[:3, :3], b[:3, :3], s)
    return out
