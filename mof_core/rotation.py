"""Rotation representations: column-6D (MoF's), row-6D (Diffusion Policy / pytorch3d), quaternion,
axis-angle, and the projections onto SO(3).

Every function takes numpy arrays or torch tensors with any leading batch dims and returns the
same kind (numpy in, numpy out; torch in, torch out), keeps the dtype, and is differentiable in
torch.

Column-6D (MoF, Sec. 3.3). For R = [c¹ c² c³] ∈ SO(3) the representation is the first two
*columns*, d = [c¹, c²] ∈ ℝ⁶. A frame change R ↦ ᵐR_c R maps every column c ↦ ᵐR_c c, so the
column-6D of a rotated pose is the rotated columns: the change of frame is *linear* in d and is
defined for any d ∈ ℝ⁶ (noisy diffusion states included). Decoding a clean prediction back to a
matrix uses Gram-Schmidt:

    b¹ = a¹/‖a¹‖,   b² = (a² − (b¹·a²) b¹)/‖·‖,   b³ = b¹ × b²,   R = [b¹ b² b³].

Row-6D (Diffusion Policy, pytorch3d ``matrix_to_rotation_6d``) stores the first two *rows*
[r¹, r²]. Under R ↦ ᵐR_c R the new rows mix all three old rows (r'ⁱ = Σⱼ (ᵐR_c)ᵢⱼ rʲ, with r³
not stored), so a frame change needs the full matrix, i.e. an orthogonalization first: this is
why MoF uses columns. `row6_to_col6` brings a row-6D dataset in (through Gram-Schmidt, which is
exact for clean rotations).

Quaternions default to scalar-first (w, x, y, z), the convention of MuJoCo and pytorch3d; pass
``scalar_first=False`` for SciPy / ROS (x, y, z, w).
"""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np
import torch

#: numpy array or torch tensor; functions return the kind they are given (Any-bounded so one body
#: serves both backends under mypy).
Array = TypeVar("Array", bound=Any)

#: Smallest vector norm Gram-Schmidt accepts: a guard against dividing by (near) zero, not a
#: validation tolerance (it is below float32 resolution, and the frame math must stay exact for
#: any input it can represent). Input that must name a usable rotation (a chunk the controller
#: executes) is checked with a tolerance that means something in `mof_core.control.chunk`
#: (``scheduler.min_rotation_column_sine``).
DEGENERATE_NORM = 1e-9


# ----------------------------------------------------------------------------------------------
# Backend helpers (shared with frames.py and normalizer.py): numpy and torch through one code path
# ----------------------------------------------------------------------------------------------
def is_torch(x: Any) -> bool:
    return isinstance(x, torch.Tensor)


def as_array(x: Any, name: str) -> Any:
    """Accept a numpy array or torch tensor (lists become float64 numpy); floats only."""
    if isinstance(x, torch.Tensor):
        if not torch.is_floating_point(x):
            raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
        return x
    arr = np.asarray(x)
    if arr.dtype.kind in "iub":
        arr = arr.astype(np.float64)
    if arr.dtype.kind != "f":
        raise ValueError(f"{name} must be a floating-point array, got dtype {arr.dtype}")
    return arr


def check_finite(x: Any, name: str) -> None:
    """Raise ValueError naming `name` when x holds NaN or inf."""
    ok = bool(torch.isfinite(x).all()) if is_torch(x) else bool(np.isfinite(x).all())
    if not ok:
        raise ValueError(f"{name} contains NaN or inf")


def check_trailing_shape(x: Any, shape: tuple[int, ...], name: str) -> None:
    if tuple(x.shape[x.ndim - len(shape) :]) != shape or x.ndim < len(shape):
        want = "(..., " + ", ".join(str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def _cat(xs: list[Any], axis: int) -> Any:
    return torch.cat(xs, dim=axis) if is_torch(xs[0]) else np.concatenate(xs, axis=axis)


def _stack(xs: list[Any], axis: int) -> Any:
    return torch.stack(xs, dim=axis) if is_torch(xs[0]) else np.stack(xs, axis=axis)


def _norm(x: Any, keepdims: bool = True) -> Any:
    if is_torch(x):
        return torch.linalg.vector_norm(x, dim=-1, keepdim=keepdims)
    return np.linalg.norm(x, axis=-1, keepdims=keepdims)


def _cross(a: Any, b: Any) -> Any:
    return torch.linalg.cross(a, b, dim=-1) if is_torch(a) else np.cross(a, b, axis=-1)


def _sqrt(x: Any) -> Any:
    return torch.sqrt(x) if is_torch(x) else np.sqrt(x)


def _where(c: Any, a: Any, b: Any) -> Any:
    return torch.where(c, a, b) if is_torch(a) else np.where(c, a, b)


def _min_value(x: Any) -> float:
    if is_torch(x):
        return float(x.detach().min()) if x.numel() else float("inf")
    return float(x.min()) if x.size else float("inf")


def _dot(a: Any, b: Any) -> Any:
    """Inner product over the last axis, kept as a length-1 axis."""
    return (a * b).sum(-1, keepdim=True) if is_torch(a) else (a * b).sum(-1, keepdims=True)


def transpose_last(x: Array) -> Array:
    """Swap the last two axes (matrix transpose over any batch dims)."""
    return x.transpose(-1, -2) if is_torch(x) else np.swapaxes(x, -1, -2)


def eye_like(x: Any, n: int) -> Any:
    if is_torch(x):
        return torch.eye(n, dtype=x.dtype, device=x.device)
    return np.eye(n, dtype=x.dtype)


# ----------------------------------------------------------------------------------------------
# Column-6D and row-6D
# ----------------------------------------------------------------------------------------------
def matrix_to_col6(R: Array) -> Array:
    """(..., 3, 3) rotation → (..., 6) = [R[:, 0], R[:, 1]] (first two columns)."""
    R = as_array(R, "R")
    check_trailing_shape(R, (3, 3), "R")
    return _cat([R[..., :, 0], R[..., :, 1]], -1)


def gram_schmidt(a1: Array, a2: Array) -> Array:
    """Two (..., 3) vectors → the (..., 3, 3) rotation [b¹ b² b¹×b²] Gram-Schmidt makes of them.

    Raises ValueError when a¹ is (near) zero or a² is (near) parallel to a¹: such a 6-D vector
    names no rotation.
    """
    n1 = _norm(a1)
    if _min_value(n1) < DEGENERATE_NORM:
        raise ValueError("gram_schmidt: first rotation vector has (near) zero norm")
    b1 = a1 / n1
    u2 = a2 - _dot(b1, a2) * b1
    n2 = _norm(u2)
    if _min_value(n2) < DEGENERATE_NORM:
        raise ValueError("gram_schmidt: second rotation vector is (near) parallel to the first")
    b2 = u2 / n2
    b3 = _cross(b1, b2)
    return _stack([b1, b2, b3], -1)


def col6_to_matrix(d6: Array) -> Array:
    """(..., 6) column-6D → (..., 3, 3) rotation, with Gram-Schmidt (for clean predictions only:
    never apply this inside the denoising loop, see `mof_core.frames`)."""
    d6 = as_array(d6, "d6")
    check_trailing_shape(d6, (6,), "d6")
    check_finite(d6, "d6")
    return gram_schmidt(d6[..., 0:3], d6[..., 3:6])


def matrix_to_row6(R: Array) -> Array:
    """(..., 3, 3) → (..., 6) = [R[0, :], R[1, :]], pytorch3d's ``matrix_to_rotation_6d`` (used by
    Diffusion Policy)."""
    R = as_array(R, "R")
    check_trailing_shape(R, (3, 3), "R")
    return _cat([R[..., 0, :], R[..., 1, :]], -1)


def row6_to_matrix(d6: Array) -> Array:
    """(..., 6) row-6D → (..., 3, 3), pytorch3d's ``rotation_6d_to_matrix`` (Gram-Schmidt on rows)."""
    d6 = as_array(d6, "d6")
    check_trailing_shape(d6, (6,), "d6")
    check_finite(d6, "d6")
    return transpose_last(gram_schmidt(d6[..., 0:3], d6[..., 3:6]))


def row6_to_col6(d6: Array) -> Array:
    """Convert a (clean) row-6D rotation to column-6D (needs the full matrix, hence Gram-Schmidt)."""
    return matrix_to_col6(row6_to_matrix(d6))


def col6_to_row6(d6: Array) -> Array:
    """Convert a (clean) column-6D rotation to row-6D."""
    return matrix_to_row6(col6_to_matrix(d6))


# ----------------------------------------------------------------------------------------------
# Quaternions and axis-angle
# ----------------------------------------------------------------------------------------------
def quaternion_to_matrix(q: Array, *, scalar_first: bool = True) -> Array:
    """(..., 4) quaternion (normalized here; q and −q give the same R) → (..., 3, 3).

    R = I + 2w[v]ₓ + 2[v]ₓ² for the unit quaternion (w, v).
    """
    q = as_array(q, "q")
    check_trailing_shape(q, (4,), "q")
    check_finite(q, "q")
    n = _norm(q)
    if _min_value(n) < DEGENERATE_NORM:
        raise ValueError("q has (near) zero norm: not a rotation")
    q = q / n
    if scalar_first:
        w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    else:
        x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return _stack([_stack(r, -1) for r in rows], -2)


def matrix_to_quaternion(R: Array, *, scalar_first: bool = True) -> Array:
    """(..., 3, 3) rotation → (..., 4) unit quaternion with w ≥ 0 (Shepperd's method: of the four
    candidate formulas the one with the largest denominator is used, so it is stable everywhere)."""
    R = as_array(R, "R")
    check_trailing_shape(R, (3, 3), "R")
    check_finite(R, "R")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    m01, m02, m10, m12, m20, m21 = R[..., 0, 1], R[..., 0, 2], R[..., 1, 0], R[..., 1, 2], R[..., 2, 0], R[..., 2, 1]
    # 4w², 4x², 4y², 4z² (clamped at 0 so sqrt stays real and differentiable away from 0)
    sq = _stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1
    )
    if is_torch(sq):
        s = torch.sqrt(torch.clamp(sq, min=1e-12))
    else:
        s = np.sqrt(np.maximum(sq, 1e-12))
    # Candidate quaternions (w, x, y, z), each scaled by 1/(2·its own large component).
    cands = _stack(
        [
            _stack([s[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], -1),
            _stack([m21 - m12, s[..., 1] ** 2, m10 + m01, m02 + m20], -1),
            _stack([m02 - m20, m10 + m01, s[..., 2] ** 2, m12 + m21], -1),
            _stack([m10 - m01, m20 + m02, m21 + m12, s[..., 3] ** 2], -1),
        ],
        -2,
    ) / (2 * s[..., :, None])
    q: Any
    if is_torch(sq):
        best = sq.argmax(dim=-1)
        idx = best[..., None, None].expand(*best.shape, 1, 4)
        q = torch.gather(cands, -2, idx)[..., 0, :]
        q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
        q = torch.where(q[..., :1] < 0, -q, q)
    else:
        best = sq.argmax(axis=-1)
        q = np.take_along_axis(cands, best[..., None, None].repeat(4, axis=-1), axis=-2)[..., 0, :]
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        q = np.where(q[..., :1] < 0, -q, q)
    if not scalar_first:
        q = _cat([q[..., 1:], q[..., :1]], -1)
    return q


def axis_angle_to_matrix(v: Array) -> Array:
    """(..., 3) rotation vector θ·k (k unit axis) → (..., 3, 3), Rodrigues:

    R = I + sin θ [k]ₓ + (1 − cos θ)[k]ₓ², computed as a quaternion (cos θ/2, sin(θ/2) k) so it is
    smooth at θ = 0 (sin(θ/2)/θ → 1/2).
    """
    v = as_array(v, "v")
    check_trailing_shape(v, (3,), "v")
    check_finite(v, "v")
    q: Any
    if is_torch(v):
        theta = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
        small = theta < 1e-6
        safe = torch.where(small, torch.ones_like(theta), theta)
        half_sinc = torch.where(small, 0.5 - theta**2 / 48, torch.sin(safe / 2) / safe)
        q = torch.cat([torch.cos(theta / 2), v * half_sinc], dim=-1)
    else:
        theta_n = np.linalg.norm(v, axis=-1, keepdims=True)
        small_n = theta_n < 1e-6
        safe_n = np.where(small_n, 1.0, theta_n)
        half_sinc_n = np.where(small_n, 0.5 - theta_n**2 / 48, np.sin(safe_n / 2) / safe_n)
        q = np.concatenate([np.cos(theta_n / 2), v * half_sinc_n], axis=-1).astype(v.dtype)
    return quaternion_to_matrix(q)


def matrix_to_axis_angle(R: Array) -> Array:
    """(..., 3, 3) rotation → (..., 3) rotation vector with angle θ ∈ [0, π]."""
    q = matrix_to_quaternion(R)
    w, xyz = q[..., :1], q[..., 1:]
    s: Any
    factor: Any
    if is_torch(q):
        s = torch.linalg.vector_norm(xyz, dim=-1, keepdim=True)
        theta = 2 * torch.atan2(s, w)
        small = s < 1e-7
        safe = torch.where(small, torch.ones_like(s), s)
        factor = torch.where(small, 2 / w.clamp(min=1e-12), theta / safe)
    else:
        s = np.linalg.norm(xyz, axis=-1, keepdims=True)
        theta_n = 2 * np.arctan2(s, w)
        small_n = s < 1e-7
        safe_n = np.where(small_n, 1.0, s)
        factor = np.where(small_n, 2 / np.maximum(w, 1e-12), theta_n / safe_n)
    return xyz * factor


#: Representations `to_col6` brings in, with their trailing shapes.
REPRESENTATIONS: dict[str, tuple[int, ...]] = {
    "col6": (6,),
    "row6": (6,),
    "matrix": (3, 3),
    "quaternion_wxyz": (4,),
    "quaternion_xyzw": (4,),
    "axis_angle": (3,),
}


def to_col6(rot: Array, representation: str) -> Array:
    """Bring a dataset's (clean) rotations into column-6D: ``representation`` is one of
    `REPRESENTATIONS` (row-6D as in Diffusion Policy / pytorch3d, quaternions in either order,
    axis-angle, matrices). "col6" is returned unchanged (no projection)."""
    if representation not in REPRESENTATIONS:
        raise ValueError(f"unknown rotation representation {representation!r}; known: {', '.join(REPRESENTATIONS)}")
    rot = as_array(rot, "rot")
    check_trailing_shape(rot, REPRESENTATIONS[representation], "rot")
    if representation == "col6":
        return rot
    if representation == "row6":
        return row6_to_col6(rot)
    if representation == "matrix":
        return matrix_to_col6(rot)
    if representation == "axis_angle":
        return matrix_to_col6(axis_angle_to_matrix(rot))
    return matrix_to_col6(quaternion_to_matrix(rot, scalar_first=representation == "quaternion_wxyz"))


# ----------------------------------------------------------------------------------------------
# Projections onto SO(3) (the "w/ Ortho Proj" ablation and decoding)
# ----------------------------------------------------------------------------------------------
def project_to_so3(M: Array) -> Array:
    """Orthogonal (Frobenius-nearest) projection of (..., 3, 3) matrices onto SO(3):
    M = U Σ Vᵀ ↦ U diag(1, 1, det(U Vᵀ)) Vᵀ."""
    M = as_array(M, "M")
    check_trailing_shape(M, (3, 3), "M")
    check_finite(M, "M")
    if is_torch(M):
        U, _, Vh = torch.linalg.svd(M)
        d = torch.sign(torch.linalg.det(U @ Vh))
        d = torch.where(d == 0, torch.ones_like(d), d)
        D = torch.ones(*M.shape[:-1], dtype=M.dtype, device=M.device)
        D = torch.cat([D[..., :2], d[..., None]], dim=-1)
        return (U * D[..., None, :]) @ Vh
    U_n, _, Vh_n = np.linalg.svd(M)
    d_n = np.sign(np.linalg.det(U_n @ Vh_n))
    d_n = np.where(d_n == 0, 1.0, d_n)
    D_n = np.concatenate([np.ones((*M.shape[:-2], 2), dtype=M.dtype), d_n[..., None].astype(M.dtype)], axis=-1)
    return (U_n * D_n[..., None, :]) @ Vh_n


def project_col6(d6: Array, method: str = "svd") -> Array:
    """Project (..., 6) column-6D vectors (possibly noisy) onto the column-6D of a rotation.

    ``method="svd"``: the orthogonal projection of the 3×2 matrix [a¹ a²] onto matrices with
    orthonormal columns (A = U Σ Vᵀ ↦ U Vᵀ, the Frobenius-nearest such pair).
    ``method="gram_schmidt"``: the Gram-Schmidt decoding Diffusion Policy uses.
    """
    d6 = as_array(d6, "d6")
    check_trailing_shape(d6, (6,), "d6")
    check_finite(d6, "d6")
    if method == "gram_schmidt":
        return matrix_to_col6(gram_schmidt(d6[..., 0:3], d6[..., 3:6]))
    if method != "svd":
        raise ValueError(f"method must be 'svd' or 'gram_schmidt', got {method!r}")
    A = _stack([d6[..., 0:3], d6[..., 3:6]], -1)  # (..., 3, 2)
    if is_torch(A):
        U, _, Vh = torch.linalg.svd(A, full_matrices=False)
    else:
        U, _, Vh = np.linalg.svd(A, full_matrices=False)
    Q = U @ Vh
    return _cat([Q[..., :, 0], Q[..., :, 1]], -1)


def rotation_angle_between(Ra: Any, Rb: Any) -> Any:
    """Geodesic angle (rad) between rotations: arccos((tr(Raᵀ Rb) − 1)/2), for tests and metrics."""
    tr = (Ra * Rb).sum(-1).sum(-1)
    c = (tr - 1) / 2
    if is_torch(c):
        return torch.arccos(torch.clamp(c, -1.0, 1.0))
    return np.arccos(np.clip(c, -1.0, 1.0))
