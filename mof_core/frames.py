"""The frame family of MoF and the exact frame-change operators for noisy actions (Sec. 3.2-3.3,
App. A.1, B.1, B.2).

Notation. ᵐT_c = (ᵐR_c, ᵐt_c) ∈ SE(3) maps canonical-frame coordinates to expert-frame coordinates
(a point p_c becomes p_m = ᵐR_c p_c + ᵐt_c). Every function takes one transform *per arm* (a frame
such as base_rel or rel_traj re-centres each arm differently), shape (..., n, 4, 4) with n =
``layout.n_transforms``: index i is ``layout.arms[i]``, and a layout with point channels (the
look-at point) takes one more transform, the last, for its points.

Operators (App. B.1), for each arm and action step of x = [p, c¹, c², g] and each point q:

    state  𝒯:  p ↦ R p + t,   cⁱ ↦ R cⁱ,   g ↦ g,   q ↦ R_q q + t_q      (affine: 𝒯(x) = A x + b)
    noise  𝐓:  p ↦ R p,       cⁱ ↦ R cⁱ,   g ↦ g,   q ↦ R_q q            (linear: 𝐓(ε) = A ε)

Both are defined for any x ∈ ℝ^dim (noisy rotation columns need not be orthonormal), are exact
inverses of the operators of the inverse transform, compose (ᵃT_b ᵇT_c gives ᵃ𝒯_b ∘ ᵇ𝒯_c), and 𝐓
maps N(0, I) to N(0, I) (A is orthogonal). A denoiser step of MoF is::

    T = canonical_to_expert("base_rel", "left", ee_left, ee_right)       # ᵐT_c
    x_m = transform_state(x_c, T, layout)                                # expert input
    eps_c = transform_noise(eps_m, invert_transforms(T), layout)         # prediction back in c

Frames (``frame_transforms``), from the EE poses ᵇT_l, ᵇT_r in the base frame at the newest
observation step:

    base      ᵐT_b = I for both arms
    left      ᵐT_b = (ᵇT_l)⁻¹ for both arms (the look-at point too)
    right     ᵐT_b = (ᵇT_r)⁻¹ for both arms (the look-at point too)
    base_rel  arm a: (I, −p_a): base-frame rotations, each arm re-centred at its current position;
              the look-at point stays in the base frame
    rel_traj  arm a: (ᵇT_a)⁻¹, each arm in its own current EE frame; the look-at point in the left
              EE frame (App. C, as the paper does on the real robot)

Observations (App. B.2): `express_proprio` puts a proprioception history into an expert's
frame after bringing every step into the newest step's base frame with the odometry
(`base_motion_to_newest`); `express_objects` shows object poses from each arm slot of a frame.

Numpy in → numpy out, torch in → torch out (same dtype, differentiable). Validation (shapes,
NaN/inf, rigidity of T) runs at the API edge; pass ``validate=False`` inside a denoising loop
whose transforms were validated once.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mof_core.action_space import ActionLayout
from mof_core.rigid import rotation_defect
from mof_core.rotation import (
    Array,
    _cat,
    _stack,
    as_array,
    check_finite,
    check_trailing_shape,
    eye_like,
    is_torch,
    project_col6,
    transpose_last,
)

#: The frames a MoF expert can use. ``base`` is the identity frame (a single-frame DP baseline).
FRAME_NAMES: tuple[str, ...] = ("base", "left", "right", "base_rel", "rel_traj")
#: The paper's expert set and canonical frame (App. C.3).
PAPER_EXPERTS: tuple[str, ...] = ("base_rel", "left", "right", "rel_traj")
PAPER_CANONICAL = "base_rel"

#: Frame in which each expert's proprioception is expressed (App. B.2: base_rel and rel_traj share
#: the base-frame proprioceptive features). Pass ``proprio_frame="left"`` to `express_proprio`
#: for the real-robot rel_traj variant.
PROPRIO_FRAME: dict[str, str] = {
    "base": "base",
    "left": "left",
    "right": "right",
    "base_rel": "base",
    "rel_traj": "base",
}


#: Largest |RᵀR − I| and |last row − (0, 0, 0, 1)| accepted as rigid. float64 allows the rounding
#: of poses stored as float32 (≈1e-7) and cast up; a scale or shear of 1e-4 is still refused.
RIGID_TOLERANCE_FLOAT64 = 1e-5
RIGID_TOLERANCE_FLOAT32 = 1e-4


def _rigid_tolerance(x: Any) -> float:
    low = (np.float16, np.float32, torch.float16, torch.bfloat16, torch.float32)
    return RIGID_TOLERANCE_FLOAT32 if x.dtype in low else RIGID_TOLERANCE_FLOAT64


# ----------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------
def check_rigid(T: Array, name: str = "T") -> None:
    """Raise ValueError naming `name` unless every (..., 4, 4) matrix is a finite rigid transform:
    RᵀR = I (within a dtype tolerance), det R = +1, last row (0, 0, 0, 1)."""
    check_trailing_shape(T, (4, 4), name)
    check_finite(T, name)
    tol = _rigid_tolerance(T)
    R = T[..., :3, :3]
    last = T[..., 3, :]
    eye4 = eye_like(T, 4)[3]
    if is_torch(T):
        with torch.no_grad():
            row_err = float((last - eye4).abs().amax()) if T.numel() else 0.0
            orth_err = float((transpose_last(R) @ R - eye_like(T, 3)).abs().amax()) if T.numel() else 0.0
            det_min = float(torch.linalg.det(R).amin()) if T.numel() else 1.0
    else:
        row_err = float(np.abs(last - eye4).max()) if T.size else 0.0
        orth_err, det_min = rotation_defect(R) if T.size else (0.0, 1.0)
    if row_err > tol:
        raise ValueError(f"{name} is not homogeneous: last row differs from (0, 0, 0, 1) by {row_err:.3g}")
    if orth_err > tol:
        raise ValueError(f"{name} is not rigid: |RᵀR − I| = {orth_err:.3g} > {tol:g}")
    if det_min <= 0:
        raise ValueError(f"{name} is not a proper rotation: det R = {det_min:.3g} (a reflection)")


def _check_state(x: Any, layout: ActionLayout, name: str) -> Any:
    x = as_array(x, name)
    if x.ndim < 2 or x.shape[-1] != layout.dim:
        raise ValueError(f"{name} must have shape (..., horizon, {layout.dim}) for this layout, got {tuple(x.shape)}")
    check_finite(x, name)
    return x


def _check_transforms(T: Any, layout: ActionLayout, x: Any, name: str) -> Any:
    T = as_array(T, name)
    n = layout.n_transforms
    if T.ndim < 3 or tuple(T.shape[-3:]) != (n, 4, 4):
        raise ValueError(
            f"{name} must have shape (..., {n}, 4, 4): one transform per arm"
            + (" plus one for the point channels" if layout.points else "")
            + f", got {tuple(T.shape)}"
        )
    if is_torch(T) != is_torch(x):
        raise ValueError(f"{name} and the state must both be numpy arrays or both torch tensors")
    try:
        np.broadcast_shapes(tuple(x.shape[:-2]), tuple(T.shape[:-3]))
    except ValueError:
        raise ValueError(
            f"leading dims of the state {tuple(x.shape[:-2])} and of {name} {tuple(T.shape[:-3])} do not broadcast"
        ) from None
    check_rigid(T, name)
    return T


# ----------------------------------------------------------------------------------------------
# The vector-group kernel: every operator is y_g = M_g v_g + b_g on the 3-vectors of the layout
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _LayoutIndex:
    """Precomputed gather/scatter indices of a layout's 3-vector groups."""

    n_groups: int
    group_transform: np.ndarray  # (G,) which transform slot each group uses
    group_is_translational: np.ndarray  # (G,) position or point (gets + t)
    vector_channels: np.ndarray  # (3G,) channel indices in group order
    passthrough: np.ndarray  # channels the operators leave unchanged
    inverse: np.ndarray | None  # undoes cat([vector_channels, passthrough]); None if identity
    vectors_leading: bool  # vector_channels == arange(3G): a plain slice suffices


def layout_index(layout: ActionLayout) -> _LayoutIndex:
    cached = layout.__dict__.get("_frames_index")
    if cached is not None:
        return cached
    groups = layout.vector_groups
    vec = np.array([c for s, _, _ in groups for c in range(s.start, s.stop)], dtype=np.int64)
    passthrough = np.array(sorted(set(range(layout.dim)) - set(vec.tolist())), dtype=np.int64)
    order = np.concatenate([vec, passthrough])
    inverse = np.argsort(order)
    idx = _LayoutIndex(
        n_groups=len(groups),
        group_transform=np.array([i for _, _, i in groups], dtype=np.int64),
        group_is_translational=np.array([kind != "rotation" for _, kind, _ in groups]),
        vector_channels=vec,
        passthrough=passthrough,
        inverse=None if np.array_equal(inverse, np.arange(layout.dim)) else inverse,
        vectors_leading=bool(np.array_equal(vec, np.arange(len(vec)))),
    )
    object.__setattr__(layout, "_frames_index", idx)
    return idx


#: (id of an index array, device) -> (the array, kept alive so its id stays unique; its tensor)
_DEVICE_INDEX: dict[tuple[int, str], tuple[np.ndarray, torch.Tensor]] = {}


def _index_like(idx: np.ndarray, x: Any) -> Any:
    """The index array as x's kind; torch copies are cached per device (no host→device copy per call)."""
    if not is_torch(x):
        return idx
    key = (id(idx), str(x.device))
    hit = _DEVICE_INDEX.get(key)
    if hit is None:
        hit = (idx, torch.as_tensor(idx, device=x.device))
        _DEVICE_INDEX[key] = hit
    return hit[1]


def apply_vector_affine(x: Any, layout: ActionLayout, M: Any, b: Any) -> Any:
    """The common kernel (no validation): for every 3-vector group g of the layout (in
    ``layout.vector_groups`` order) and every step, v_g ↦ M_g v_g + b_g; other channels unchanged.

    x (..., H, dim); M (..., G, 3, 3); b (..., G, 3) or None. Leading dims broadcast.
    """
    li = layout_index(layout)
    G = li.n_groups
    if li.vectors_leading:
        v = x[..., : 3 * G]
    else:
        v = x[..., _index_like(li.vector_channels, x)]
    v = v.reshape(*v.shape[:-1], G, 3)  # (..., H, G, 3)
    y = (M[..., None, :, :, :] @ v[..., None])[..., 0]  # (..., 1, G, 3, 3) @ (..., H, G, 3, 1)
    if b is not None:
        y = y + b[..., None, :, :]
    y = y.reshape(*y.shape[:-2], 3 * G)
    rest = x[..., _index_like(li.passthrough, x)] if len(li.passthrough) else None
    out: Any
    if rest is not None:
        if is_torch(y):
            rest = rest.expand(*y.shape[:-1], rest.shape[-1])
            out = torch.cat([y, rest], dim=-1)
        else:
            rest = np.broadcast_to(rest, (*y.shape[:-1], rest.shape[-1]))
            out = np.concatenate([y, rest], axis=-1)
    else:
        out = y
    if li.inverse is not None:
        out = out[..., _index_like(li.inverse, x)]
    return out


def _group_rotations(T: Any, layout: ActionLayout) -> tuple[Any, Any]:
    """Per-group rotation (..., G, 3, 3) and translation (..., G, 3) (zero on rotation groups)."""
    li = layout_index(layout)
    gi = _index_like(li.group_transform, T)
    R = T[..., :3, :3][..., gi, :, :]
    mask = _index_like(li.group_is_translational, T)
    t = T[..., :3, 3][..., gi, :]
    t = t * (mask[:, None].to(T.dtype) if is_torch(T) else mask[:, None].astype(T.dtype))
    return R, t


# ----------------------------------------------------------------------------------------------
# The operators 𝒯 and 𝐓
# ----------------------------------------------------------------------------------------------
def _operator_inputs(x: Array, T: Array, layout: ActionLayout, validate: bool, name: str) -> tuple[Array, Array, Array]:
    """Checked state and the per-group rotations / translations of T, in x's dtype (𝒯 and 𝐓 share this)."""
    if validate:
        x = _check_state(x, layout, name)
        T = _check_transforms(T, layout, x, "T")
    if is_torch(T) and T.dtype != x.dtype:
        T = T.to(x.dtype)
    R, t = _group_rotations(T, layout)
    return x, R, t


def transform_state(x: Array, T: Array, layout: ActionLayout, *, validate: bool = True) -> Array:
    """The action-state operator ᵐ𝒯_c: positions and points R p + t, rotation columns R c,
    grippers unchanged. x (..., horizon, dim), T = ᵐT_c (..., n, 4, 4); returns (..., horizon, dim)
    over the broadcast leading dims. No SO(3) projection: noisy columns are transformed as vectors."""
    x, R, t = _operator_inputs(x, T, layout, validate, "x")
    return apply_vector_affine(x, layout, R, t)


def transform_noise(eps: Array, T: Array, layout: ActionLayout, *, validate: bool = True) -> Array:
    """The noise operator ᵐ𝐓_c: like `transform_state` without the translation (ε is a difference
    of states, so it transforms as a direction). Orthogonal: ‖𝐓ε‖ = ‖ε‖, N(0, I) stays N(0, I)."""
    eps, R, _ = _operator_inputs(eps, T, layout, validate, "eps")
    return apply_vector_affine(eps, layout, R, None)


def invert_transforms(T: Any) -> Any:
    """Inverse of each rigid (..., 4, 4) transform: (R, t)⁻¹ = (Rᵀ, −Rᵀ t) (exact, no matrix inverse)."""
    T = as_array(T, "T")
    check_trailing_shape(T, (4, 4), "T")
    Rt = transpose_last(T[..., :3, :3])
    t = -(Rt @ T[..., :3, 3:4])
    top = _cat([Rt, t], -1)
    bottom = eye_like(T, 4)[3:4]
    if is_torch(T):
        return torch.cat([top, bottom.expand(*top.shape[:-2], 1, 4)], dim=-2)
    return np.concatenate([top, np.broadcast_to(bottom, (*top.shape[:-2], 1, 4))], axis=-2)


def compose_transforms(A: Array, B: Array) -> Array:
    """Per-slot product A B (first B, then A): ᵃT_b ᵇT_c = ᵃT_c."""
    return A @ B


def transform_points(p: Array, T: Array) -> Array:
    """Points (..., 3) ↦ R p + t for transforms (..., 4, 4) (leading dims broadcast)."""
    return (T[..., :3, :3] @ p[..., None])[..., 0] + T[..., :3, 3]


def transform_poses(P: Array, T: Array) -> Array:
    """Poses (..., 4, 4) expressed in a new frame: ᵐP = ᵐT_b ᵇP."""
    return T @ P


# ----------------------------------------------------------------------------------------------
# The frame family
# ----------------------------------------------------------------------------------------------
def _identity_like(ee: Any) -> Any:
    eye = eye_like(ee, 4)
    if is_torch(ee):
        return eye.expand(*ee.shape[:-2], 4, 4)
    return np.broadcast_to(eye, ee.shape)


def _recentre(ee: Any) -> Any:
    """(I, −p): base-frame rotation, origin moved to the EE position."""
    I4 = _identity_like(ee)
    t = -ee[..., :3, 3:4]
    if is_torch(ee):
        return torch.cat([torch.cat([I4[..., :3, :3], t], dim=-1), I4[..., 3:4, :]], dim=-2)
    return np.concatenate([np.concatenate([I4[..., :3, :3], t], axis=-1), I4[..., 3:4, :]], axis=-2)


def _check_ee(ee_left: Any, ee_right: Any) -> tuple[Any, Any]:
    ee_left = as_array(ee_left, "ee_left")
    ee_right = as_array(ee_right, "ee_right")
    if is_torch(ee_left) != is_torch(ee_right):
        raise ValueError("ee_left and ee_right must both be numpy arrays or both torch tensors")
    check_rigid(ee_left, "ee_left")
    check_rigid(ee_right, "ee_right")
    if tuple(ee_left.shape) != tuple(ee_right.shape):
        raise ValueError(f"ee_left {tuple(ee_left.shape)} and ee_right {tuple(ee_right.shape)} must have one shape")
    return ee_left, ee_right


def frame_transforms(
    name: str, ee_left: Array, ee_right: Array, layout: ActionLayout | None = None, *, validate: bool = True
) -> Array:
    """ᵐT_b: the transforms from the base frame to frame `name`, shape (..., n, 4, 4).

    ee_left, ee_right: (..., 4, 4) EE poses in the base frame at the newest observation step
    (pass ``obs["ee_left"][:, -1]``). n = 2 (left arm, right arm), or ``layout.n_transforms``
    (a third for the look-at point) when a layout with points is given. See the module docstring
    for the definitions of the frames.
    """
    if name not in FRAME_NAMES:
        raise ValueError(f"unknown frame {name!r}; known frames: {', '.join(FRAME_NAMES)}")
    if validate:
        ee_left, ee_right = _check_ee(ee_left, ee_right)
    if layout is not None and layout.n_arms != 2:
        raise ValueError(f"frame_transforms needs a two-arm layout, got arms {[a.name for a in layout.arms]}")
    with_point = layout is not None and bool(layout.points)
    if name == "base":
        slots = [_identity_like(ee_left)] * (3 if with_point else 2)
    elif name in ("left", "right"):
        inv = invert_transforms(ee_left if name == "left" else ee_right)
        slots = [inv] * (3 if with_point else 2)
    elif name == "base_rel":
        slots = [_recentre(ee_left), _recentre(ee_right)] + ([_identity_like(ee_left)] if with_point else [])
    else:  # rel_traj
        inv_l = invert_transforms(ee_left)
        slots = [inv_l, invert_transforms(ee_right)] + ([inv_l] if with_point else [])
    return _stack(slots, -3)


def canonical_to_expert(
    canonical: str,
    expert: str,
    ee_left: Array,
    ee_right: Array,
    layout: ActionLayout | None = None,
    *,
    validate: bool = True,
) -> Array:
    """ᵐT_c = ᵐT_b (ᶜT_b)⁻¹ per slot: takes canonical-frame coordinates to the expert frame.
    Shape (..., n, 4, 4) as in `frame_transforms`. The canonical frame is a free choice (the
    paper uses base_rel and ablates the others)."""
    Tm = frame_transforms(expert, ee_left, ee_right, layout, validate=validate)
    if canonical == expert:
        eye = _identity_like(Tm)
        return eye.clone() if is_torch(eye) else eye.copy()
    Tc = frame_transforms(canonical, ee_left, ee_right, layout, validate=False)
    return Tm @ invert_transforms(Tc)


def stack_expert_transforms(
    canonical: str,
    experts: tuple[str, ...] | list[str],
    ee_left: Array,
    ee_right: Array,
    layout: ActionLayout | None = None,
) -> Array:
    """(E, ..., n, 4, 4): `canonical_to_expert` for every expert, stacked on a new leading axis,
    so one `transform_state` call makes every expert's input (output (E, ..., horizon, dim))."""
    ee_left, ee_right = _check_ee(ee_left, ee_right)
    Ts = [canonical_to_expert(canonical, e, ee_left, ee_right, layout, validate=False) for e in experts]
    return _stack(Ts, 0)


def action_to_frame(
    x: Array, name: str, ee_left: Array, ee_right: Array, layout: ActionLayout, *, from_frame: str = "base"
) -> Array:
    """Express clean or noisy actions given in `from_frame` (default: the base frame) in frame
    `name` (the per-expert training target of App. B.2, and the sequence sampler's frame change)."""
    x = _check_state(x, layout, "x")
    T = canonical_to_expert(from_frame, name, ee_left, ee_right, layout)
    return transform_state(x, T, layout, validate=False)


# ----------------------------------------------------------------------------------------------
# The ortho-projection ablation (Table 3 "w/ Ortho Proj")
# ----------------------------------------------------------------------------------------------
def project_rotation_columns(x: Array, layout: ActionLayout, method: str = "svd", *, validate: bool = True) -> Array:
    """Replace every arm's (c¹, c²) by its projection onto the column-6D of a rotation (see
    `mof_core.rotation.project_col6`), leaving positions, points and grippers unchanged.

    This is the paper's ablation: applied to noisy states before a frame change it replaces the
    diffusion state by a projected one (lossy, nonlinear); MoF itself never calls it in the loop.
    """
    if validate:
        x = _check_state(x, layout, "x")
    stacked = _stack([_cat([x[..., a.rot_col1], x[..., a.rot_col2]], -1) for a in layout.arms], -2)
    projected = project_col6(stacked, method=method)
    out: Any = x.clone() if is_torch(x) else x.copy()
    for i, a in enumerate(layout.arms):
        out[..., a.rot_col1] = projected[..., i, 0:3]
        out[..., a.rot_col2] = projected[..., i, 3:6]
    return out


# ----------------------------------------------------------------------------------------------
# Proprioception in each expert's frame (App. B.2)
# ----------------------------------------------------------------------------------------------
def proprio_frame_transform(name: str, ee_left: Array, ee_right: Array, *, proprio_frame: str | None = None) -> Array:
    """The single transform ᵐT_b (..., 4, 4) in which expert `name` sees proprioception, from the
    newest-step EE poses (..., 4, 4): left → (ᵇT_l)⁻¹, right → (ᵇT_r)⁻¹, base / base_rel / rel_traj
    → I (they share base-frame features), unless `proprio_frame` overrides it."""
    if name not in FRAME_NAMES:
        raise ValueError(f"unknown frame {name!r}; known frames: {', '.join(FRAME_NAMES)}")
    frame = proprio_frame or PROPRIO_FRAME[name]
    if frame not in ("base", "left", "right"):
        raise ValueError(f"proprio_frame must be 'base', 'left' or 'right', got {frame!r}")
    if frame == "base":
        return _identity_like(ee_left)
    return invert_transforms(ee_left if frame == "left" else ee_right)


def express_proprio(
    name: str,
    ee_left: Array,
    ee_right: Array,
    gripper: Array | None = None,
    base_pose: Array | None = None,
    head_pose: Array | None = None,
    *,
    proprio_frame: str | None = None,
) -> dict[str, Array]:
    """Proprioception over the observation history re-expressed in expert `name`'s frame.

    ee_left, ee_right: (..., T_obs, 4, 4) EE poses in the base frame *of each step* b_s; the frame
    is built at the newest step (index −1, base frame b = b_N). On a moving base an older step's
    pose is first brought into the newest base frame with the odometry (``base_pose``, ᵒT_{b,s}):

        ᵇT_ee,s = ᵇᴺT_{b,s} ᵇˢT_ee,s,    ᵇᴺT_{b,s} = (ᵒT_{b,N})⁻¹ ᵒT_{b,s}     (`base_motion_to_newest`)

    so an EE fixed in the world shows no motion while the base drives. Without ``base_pose`` the
    base is taken as fixed over the history (ᵇᴺT_{b,s} = I). Returns a dict with

    * ``ee_left``, ``ee_right``: ᵐT_b ᵇT_ee,s, (..., T_obs, 4, 4);
    * ``gripper``: unchanged (grippers carry no frame);
    * ``base_pose`` (given the (..., T_obs, 4, 4) base poses in odom): the base motion over the
      history, ᵐT_b (ᵒT_{b,newest})⁻¹ ᵒT_{b,s}, so the newest step is ᵐT_b itself;
    * ``head_pose`` (given (..., T_obs, 4, 4) in the base frame of each step): ᵐT_b ᵇT_head,s
      (brought into the newest base frame like the EE poses).
    """
    ee_left = as_array(ee_left, "ee_left")
    ee_right = as_array(ee_right, "ee_right")
    if ee_left.ndim < 3:
        raise ValueError(f"ee_left must have shape (..., T_obs, 4, 4), got {tuple(ee_left.shape)}")
    ee_left, ee_right = _check_ee(ee_left, ee_right)
    Tm = proprio_frame_transform(name, ee_left[..., -1, :, :], ee_right[..., -1, :, :], proprio_frame=proprio_frame)
    Tm_h = Tm[..., None, :, :]
    to_newest = None
    if base_pose is not None:
        base_pose = as_array(base_pose, "base_pose")
        check_rigid(base_pose, "base_pose")
        if tuple(base_pose.shape) != tuple(ee_left.shape):
            raise ValueError(f"base_pose must have shape {tuple(ee_left.shape)}, got {tuple(base_pose.shape)}")
        to_newest = base_motion_to_newest(base_pose)
        ee_left, ee_right = to_newest @ ee_left, to_newest @ ee_right
    out: dict[str, Array] = {"ee_left": Tm_h @ ee_left, "ee_right": Tm_h @ ee_right}
    if gripper is not None:
        gripper = as_array(gripper, "gripper")
        check_finite(gripper, "gripper")
        if tuple(gripper.shape[:-1]) != tuple(ee_left.shape[:-2]):
            raise ValueError(
                f"gripper must have shape {(*ee_left.shape[:-2], 'g')}, got {tuple(gripper.shape)}"
            )
        out["gripper"] = gripper
    if to_newest is not None:
        out["base_pose"] = Tm_h @ to_newest
    if head_pose is not None:
        head_pose = as_array(head_pose, "head_pose")
        check_rigid(head_pose, "head_pose")
        if tuple(head_pose.shape) != tuple(ee_left.shape):
            raise ValueError(f"head_pose must have shape {tuple(ee_left.shape)}, got {tuple(head_pose.shape)}")
        out["head_pose"] = Tm_h @ (head_pose if to_newest is None else to_newest @ head_pose)
    return out


def base_motion_to_newest(base_pose: Array) -> Array:
    """ᵇᴺT_{b,s} = (ᵒT_{b,N})⁻¹ ᵒT_{b,s} for base poses (..., T, 4, 4) in odometry: the base frame
    of every step s expressed in the newest step's (N = −1; the newest is the identity). Left-multiply
    a pose given in the base frame of step s to have it in the newest base frame."""
    base_pose = as_array(base_pose, "base_pose")
    check_trailing_shape(base_pose, (4, 4), "base_pose")
    if base_pose.ndim < 3:
        raise ValueError(f"base_pose must have shape (..., T, 4, 4), got {tuple(base_pose.shape)}")
    return invert_transforms(base_pose[..., -1:, :, :]) @ base_pose


def express_objects(name: str, ee_left: Array, ee_right: Array, objects: Array, *, validate: bool = True) -> Array:
    """Object poses seen from frame `name`, one view per arm slot of that frame.

    ee_left, ee_right: (..., 4, 4) EE poses in the base frame at the newest observation step;
    objects: (..., K, 4, 4) object poses ᵇT_k in the same base frame. With ᵐT_b[a] the transform of
    arm slot a (a = left, right) of frame `name` (`frame_transforms`, the frame that arm's actions
    are expressed in) returns (..., 2, K, 4, 4) with

        out[..., a, k] = ᵐT_b[a] ᵇT_k

    e.g. left: both views in the left EE frame; base_rel: the object relative to each hand, base
    rotation; rel_traj: the object in each hand's own frame; base: the base-frame pose twice.
    """
    objects = as_array(objects, "objects")
    if validate:
        ee_left, ee_right = _check_ee(ee_left, ee_right)
        check_rigid(objects, "objects")
    if objects.ndim < 3 or tuple(objects.shape[:-3]) != tuple(ee_left.shape[:-2]):
        raise ValueError(
            f"objects must have shape {(*ee_left.shape[:-2], 'K', 4, 4)} for EE poses {tuple(ee_left.shape)}, "
            f"got {tuple(objects.shape)}"
        )
    T = frame_transforms(name, ee_left, ee_right, validate=False)  # (..., 2, 4, 4)
    return T[..., :, None, :, :] @ objects[..., None, :, :, :]


def pose_to_vector(P: Array) -> Array:
    """(..., 4, 4) pose → (..., 9) = [p, c¹, c²] (position and column-6D), the action encoding."""
    parts = [P[..., :3, 3], P[..., :3, 0], P[..., :3, 1]]
    return _cat(parts, -1)


def proprio_vector(proprio: Mapping[str, Array], keys: tuple[str, ...] = ("ee_left", "ee_right", "gripper")) -> Array:
    """Flatten an `express_proprio` dict to (..., T_obs, F): poses as 9-D [p, c¹, c²], others as-is,
    in the order of `keys` (missing keys raise KeyError naming them)."""
    parts = []
    for k in keys:
        if k not in proprio:
            raise KeyError(f"proprio has no {k!r} (has {sorted(proprio)})")
        v = proprio[k]
        parts.append(pose_to_vector(v) if tuple(v.shape[-2:]) == (4, 4) and k != "gripper" else v)
    return _cat(parts, -1)
