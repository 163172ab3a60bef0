"""How far a matrix is from a rotation: the one test every input check of the stack applies.

A 3×3 matrix R is a rotation when it is orthonormal and proper,

    ε_orth(R) = max_ij |(RᵀR − I)_ij| = 0        and        det R = +1,

and a 4×4 matrix T is a rigid transform when its block R is one and its last row is (0, 0, 0, 1)
(checked by the callers, with their own messages). `rotation_defect` returns (ε_orth, det R) and callers compare them with their own tolerance
(1e-6 for odometry, 1e-5 for estimated object poses, a dtype tolerance in `mof_core.frames`):
a tolerance is a property of the input's source, the measure is not.

Why not NumPy's ``np.abs(R.T @ R - np.eye(3)).max()`` and ``np.linalg.det``: on a single 3×3
matrix their dispatch costs ~9 µs against ~1.3 µs for the same sums on Python floats, and the
100 Hz controller and the policy's input streams check every message (odometry, object poses).
Batches of more than `PYTHON_BATCH_LIMIT` matrices (a stored episode) take the vectorized
NumPy route. Both give the same figures to rounding (tests: random rotations, noisy non-SO(3)
matrices, reflections, against NumPy's).

Non-finite entries are not measured here: check finiteness first (`all_finite`); with a NaN the
defect is NaN, and a NaN fails every ``<= tolerance`` comparison.
"""

from __future__ import annotations

import numpy as np

#: up to this many matrices the Python-float route is faster than NumPy's vectorized one
PYTHON_BATCH_LIMIT = 8


def all_finite(x: np.ndarray) -> bool:
    """True when every entry of ``x`` is finite (``np.isfinite(x).all()``, the cheap form)."""
    return bool(np.isfinite(x).all())


def _defect_3x3(rows: list[list[float]]) -> tuple[float, float]:
    (a, b, c), (d, e, f), (g, h, i) = rows
    # (RᵀR)_jk = column j · column k; the columns are (a, d, g), (b, e, h), (c, f, i)
    orth = max(
        abs(a * a + d * d + g * g - 1.0), abs(b * b + e * e + h * h - 1.0), abs(c * c + f * f + i * i - 1.0),
        abs(a * b + d * e + g * h), abs(a * c + d * f + g * i), abs(b * c + e * f + h * i),
    )  # fmt: skip
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return orth, det


def rotation_defect(R: np.ndarray) -> tuple[float, float]:
    """(max over the matrices of ε_orth, min over them of det R) for one (3, 3) matrix or a
    stack (..., 3, 3); ValueError for another shape. An empty stack gives (0, 1)."""
    R = np.asarray(R, dtype=np.float64)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation_defect needs (..., 3, 3) matrices, got shape {R.shape}")
    if R.ndim == 2:
        orth, det = _defect_3x3(R.tolist())
        return float(orth), float(det)
    stack = R.reshape(-1, 3, 3)
    if len(stack) == 0:
        return 0.0, 1.0
    if len(stack) <= PYTHON_BATCH_LIMIT:
        defects = [_defect_3x3(rows) for rows in stack.tolist()]
        # max/min over floats skip a NaN depending on its position: NaN in any makes the result NaN
        orths = [o for o, _ in defects]
        dets = [d for _, d in defects]
        if any(o != o for o in orths) or any(d != d for d in dets):
            return float("nan"), float("nan")
        return float(max(orths)), float(min(dets))
    gram = np.einsum("kji,kjl->kil", stack, stack)
    orth_all = np.abs(gram - np.eye(3)).max(axis=(1, 2))
    det_all = np.linalg.det(stack)
    return float(orth_all.max()), float(det_all.min())


def is_rotation(R: np.ndarray, tolerance: float) -> bool:
    """Every matrix of R (3×3 or a stack) orthonormal within ``tolerance`` and proper (det > 0),
    its entries finite."""
    if not all_finite(R):
        return False
    orth, det = rotation_defect(R)
    return orth <= tolerance and det > 0.0

