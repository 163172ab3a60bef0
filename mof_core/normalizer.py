"""Normalization under which MoF's frame changes stay exact (DESIGN.md "Rules that keep MoF exact").

Per frame m, for every position group g (each arm's position, each point) and channel kind:

    positions   p̃ = (p − o_{m,g}) / s_m      one isotropic scalar s_m per frame, an offset per axis
    rot columns c̃ = c                          (already in [−1, 1]; any scaling would have to be
                                               isotropic and shared by c¹, c² — identity is simplest)
    grippers    g̃ = (g − o_g) / s_g            per channel, the same in every frame (grippers carry
                                               no frame, so 𝒯 passes them unchanged before and after)

Why a scalar s_m: for a frame change ᵐT_c = (R, t) the normalized operators are

    state   p̃_m = k R p̃_c + (R o_c + t − o_m)/s_m,   c̃_m = R c̃_c,   g̃_m = g̃_c,   k = s_c / s_m
    noise   ε̃_m^p = k R ε̃_c^p,                        ε̃_m^c = R ε̃_c^c,  ε̃_m^g = ε̃_c^g

still affine / linear and exact, and noise ε̃_c ~ N(0, I) becomes N(0, k² I) on positions and
N(0, I) elsewhere: isotropic within every 3-vector. A per-axis scale diag(σ) would give
diag(σ_m)⁻¹ R diag(σ_c) ε — an anisotropic, frame-dependent covariance. The factor k is the
price of a unit-range input for every expert; one s for all frames (k = 1) makes the normalized
noise operator orthogonal instead. Every expert denoises the same physical noisy action, so the
signal-to-noise ratio of each frame is the canonical one in every mode; the per-frame scale only
conditions each network's input and output. What the mode does change is the physical size of
the diffusion noise, s_c · N(0, I) on positions (metres): the canonical frame's scale sets it.

    position_scale_mode   s_m                          k       physical noise (positions)
    "per_frame"           frame m's own half-range      s_c/s_m  s_c
    "shared"              max over the fitted frames    1        max_m s_m
    "canonical"           the canonical frame's s_c     1        s_c

"canonical" is the one under which MoF with canonical frame c runs exactly the diffusion process
of a single-frame DP in c (same noise, same normalized canonical data in [−1, 1]), so comparing
them compares the frames and not two noise levels; "shared" adds noise as large as the widest
frame's range whichever frame is canonical (measured in docs/training.md, Fig. 1).

`NormalizedFrameOps` maps normalized canonical states / noise to normalized expert-frame states /
noise and back, exactly (the policy's hot path), for one expert or a stack of experts.
Saved with a policy as safetensors tensors plus JSON (`save` / `load`, `to_dict` / `from_dict`,
`state_dict` / `from_state_dict`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from mof_core.action_space import ActionLayout
from mof_core.frames import (
    FRAME_NAMES,
    _check_state,
    _check_transforms,
    _index_like,
    apply_vector_affine,
    check_rigid,
    frame_transforms,
    invert_transforms,
    layout_index,
    transform_state,
)
from mof_core.rotation import Array, as_array, check_finite, is_torch

SCHEMA_VERSION = 1
POSITION_SCALE_MODES = ("per_frame", "shared", "canonical")
_METADATA_KEY = "mof_frame_normalizer"


def _check_scale_mode(mode: str, canonical: str | None, frames: Any) -> None:
    if mode not in POSITION_SCALE_MODES:
        raise ValueError(f"position_scale_mode must be one of {POSITION_SCALE_MODES}, got {mode!r}")
    if mode == "canonical" and canonical not in frames:
        raise ValueError(f"position_scale_mode 'canonical' needs canonical= one of the fitted frames "
                         f"({', '.join(frames)}), got {canonical!r}")


def _positions(x: np.ndarray, layout: ActionLayout) -> np.ndarray:
    """(..., dim) → (..., P, 3) position groups (arm positions then points)."""
    return np.stack([x[..., s] for s in layout.position_groups], axis=-2)


@dataclass(eq=False)
class FrameNormalizer:
    """Frame-exact normalizer (see the module docstring for the math).

    position_scale[m]: s_m > 0 (metres per normalized unit); position_offset[m]: (P, 3) offsets of
    the P = arms + points position groups in frame m; gripper_offset / gripper_scale: one value
    per gripper channel (``layout.gripper_channels`` order), scale > 0.
    """

    layout: ActionLayout
    position_scale: dict[str, float]
    position_offset: dict[str, np.ndarray]
    gripper_offset: np.ndarray
    gripper_scale: np.ndarray
    _cache: dict[Any, Any] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        frames = tuple(self.position_scale)
        if not frames:
            raise ValueError("FrameNormalizer needs at least one frame")
        if set(frames) != set(self.position_offset):
            raise ValueError(
                f"position_scale frames {sorted(frames)} and position_offset frames "
                f"{sorted(self.position_offset)} differ"
            )
        P = len(self.layout.position_groups)
        for m in frames:
            if m not in FRAME_NAMES:
                raise ValueError(f"unknown frame {m!r} in FrameNormalizer; known: {', '.join(FRAME_NAMES)}")
            s = float(self.position_scale[m])
            if not np.isfinite(s) or s <= 0:
                raise ValueError(f"position_scale[{m!r}] must be finite and > 0, got {s}")
            self.position_scale[m] = s
            off = np.ascontiguousarray(self.position_offset[m], dtype=np.float64)
            if off.shape != (P, 3) or not np.isfinite(off).all():
                raise ValueError(f"position_offset[{m!r}] must be finite with shape ({P}, 3), got {off.shape}")
            self.position_offset[m] = off
        n_g = len(self.layout.gripper_channels)
        self.gripper_offset = np.asarray(self.gripper_offset, dtype=np.float64).reshape(-1)
        self.gripper_scale = np.asarray(self.gripper_scale, dtype=np.float64).reshape(-1)
        if self.gripper_offset.shape != (n_g,) or self.gripper_scale.shape != (n_g,):
            raise ValueError(
                f"gripper_offset and gripper_scale must have {n_g} entries, got "
                f"{self.gripper_offset.shape} and {self.gripper_scale.shape}"
            )
        if not (np.isfinite(self.gripper_offset).all() and np.isfinite(self.gripper_scale).all()):
            raise ValueError("gripper_offset / gripper_scale contain NaN or inf")
        if (self.gripper_scale <= 0).any():
            raise ValueError(f"gripper_scale must be > 0, got {self.gripper_scale}")

    def __eq__(self, other: object) -> bool:
        # value equality of the statistics (the dataclass default would compare arrays ambiguously)
        return isinstance(other, FrameNormalizer) and self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]

    @property
    def frames(self) -> tuple[str, ...]:
        return tuple(self.position_scale)

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(
        cls,
        layout: ActionLayout,
        actions_by_frame: Mapping[str, Any],
        *,
        min_position_scale: float = 1e-2,
        min_gripper_scale: float = 1e-4,
        position_scale_mode: str = "per_frame",
        canonical: str | None = None,
    ) -> FrameNormalizer:
        """Fit from actions already expressed in each frame: {frame: (..., dim)}.

        Offsets centre each position group's per-axis [min, max] box; s_m is the largest half-range
        over all groups and axes of frame m (so every position lands in [−1, 1]), at least
        `min_position_scale`. Grippers map their [min, max] onto [−1, 1] (constant channels get
        scale 1 — no information to stretch — clamped below by `min_gripper_scale`).
        ``position_scale_mode`` "shared" / "canonical" then replace every s_m by the largest one /
        by the scale of frame ``canonical`` (see the module docstring).
        """
        _check_scale_mode(position_scale_mode, canonical, actions_by_frame)
        if not actions_by_frame:
            raise ValueError("actions_by_frame is empty")
        lo_hi: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        g_lo = g_hi = None
        gc = list(layout.gripper_channels)
        for m, a in actions_by_frame.items():
            a = a.detach().cpu().numpy() if is_torch(a) else np.asarray(a)
            a = a.astype(np.float64, copy=False)
            if a.ndim < 1 or a.shape[-1] != layout.dim or a.size == 0:
                raise ValueError(f"actions_by_frame[{m!r}] must have shape (..., {layout.dim}) and be non-empty, got {a.shape}")
            check_finite(a, f"actions_by_frame[{m!r}]")
            flat = a.reshape(-1, layout.dim)
            pos = _positions(flat, layout)  # (N, P, 3)
            lo_hi[m] = (pos.min(axis=0), pos.max(axis=0))
            if gc:
                lo, hi = flat[:, gc].min(axis=0), flat[:, gc].max(axis=0)
                g_lo = lo if g_lo is None else np.minimum(g_lo, lo)
                g_hi = hi if g_hi is None else np.maximum(g_hi, hi)
        return cls._from_ranges(layout, lo_hi, g_lo, g_hi, min_position_scale, min_gripper_scale, position_scale_mode,
                                canonical)

    @classmethod
    def fit_from_chunks(
        cls,
        layout: ActionLayout,
        actions: Any,
        ee_left: Any,
        ee_right: Any,
        frames: Sequence[str],
        *,
        batch_size: int = 4096,
        min_position_scale: float = 1e-2,
        min_gripper_scale: float = 1e-4,
        position_scale_mode: str = "per_frame",
        canonical: str | None = None,
        progress: bool = False,
    ) -> FrameNormalizer:
        """Fit from training chunks in the base frame of their newest observation step:
        actions (N, horizon, dim), ee_left / ee_right (N, 4, 4) at that step. Each chunk is
        expressed in every frame of `frames` (with `frame_transforms`) and min/max are streamed in
        batches, so a large dataset needs no copy per frame."""
        actions = as_array(actions, "actions")
        if is_torch(actions):
            actions = actions.detach().cpu().double().numpy()
        ee_left = np.asarray(ee_left.detach().cpu() if is_torch(ee_left) else ee_left, dtype=np.float64)
        ee_right = np.asarray(ee_right.detach().cpu() if is_torch(ee_right) else ee_right, dtype=np.float64)
        _check_state(actions, layout, "actions")
        if actions.ndim != 3 or ee_left.shape != (actions.shape[0], 4, 4) or ee_right.shape != ee_left.shape:
            raise ValueError(
                f"fit_from_chunks needs actions (N, horizon, {layout.dim}) and ee_left/ee_right (N, 4, 4); got "
                f"{actions.shape}, {ee_left.shape}, {ee_right.shape}"
            )
        for m in frames:
            if m not in FRAME_NAMES:
                raise ValueError(f"unknown frame {m!r}; known: {', '.join(FRAME_NAMES)}")
        _check_scale_mode(position_scale_mode, canonical, frames)
        lo_hi: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        N = actions.shape[0]
        starts = range(0, N, batch_size)
        for i in tqdm(starts, desc="fit normalizer", disable=not progress):
            a = actions[i : i + batch_size]
            for m in frames:
                T = frame_transforms(m, ee_left[i : i + batch_size], ee_right[i : i + batch_size], layout)
                pos = _positions(transform_state(a, T, layout).reshape(-1, layout.dim), layout)
                lo, hi = pos.min(axis=0), pos.max(axis=0)
                if m in lo_hi:
                    lo, hi = np.minimum(lo_hi[m][0], lo), np.maximum(lo_hi[m][1], hi)
                lo_hi[m] = (lo, hi)
        gc = list(layout.gripper_channels)
        flat = actions.reshape(-1, layout.dim)
        g_lo = flat[:, gc].min(axis=0) if gc else None
        g_hi = flat[:, gc].max(axis=0) if gc else None
        return cls._from_ranges(layout, lo_hi, g_lo, g_hi, min_position_scale, min_gripper_scale, position_scale_mode,
                                canonical)

    @classmethod
    def _from_ranges(
        cls,
        layout: ActionLayout,
        lo_hi: Mapping[str, tuple[np.ndarray, np.ndarray]],
        g_lo: np.ndarray | None,
        g_hi: np.ndarray | None,
        min_position_scale: float,
        min_gripper_scale: float,
        mode: str,
        canonical: str | None = None,
    ) -> FrameNormalizer:
        if not (min_position_scale > 0 and min_gripper_scale > 0):
            raise ValueError("min_position_scale and min_gripper_scale must be > 0")
        offsets = {m: (hi + lo) / 2 for m, (lo, hi) in lo_hi.items()}
        scales = {m: max(float(((hi - lo) / 2).max()), min_position_scale) for m, (lo, hi) in lo_hi.items()}
        if mode == "shared":
            scales = dict.fromkeys(scales, max(scales.values()))
        elif mode == "canonical":
            assert canonical is not None  # _check_scale_mode
            scales = dict.fromkeys(scales, scales[canonical])
        if g_lo is None or g_hi is None:
            g_off, g_scale = np.zeros(0), np.ones(0)
        else:
            g_off = (g_hi + g_lo) / 2
            half = (g_hi - g_lo) / 2
            g_scale = np.where(half > min_gripper_scale, half, np.where(half > 0, min_gripper_scale, 1.0))
        return cls(layout, scales, offsets, g_off, g_scale)

    def with_position_scale(self, scale: float) -> FrameNormalizer:
        """A copy with s_m = ``scale`` (metres) in every frame, offsets and grippers unchanged:
        runs at one chosen physical noise level (the scale sets it, see the module docstring).
        Positions outside ±scale of the offsets normalize outside [−1, 1]."""
        return FrameNormalizer(self.layout, dict.fromkeys(self.position_scale, float(scale)),
                               {m: o.copy() for m, o in self.position_offset.items()},
                               self.gripper_offset.copy(), self.gripper_scale.copy())

    # ------------------------------------------------------------------ per-channel affine maps
    def channel_affine(self, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """(scale, shift), each (dim,), with normalize(x) = x · scale + shift (float64)."""
        if frame not in self.position_scale:
            raise ValueError(f"normalizer has no frame {frame!r} (fitted frames: {', '.join(self.frames)})")
        scale = np.ones(self.layout.dim)
        shift = np.zeros(self.layout.dim)
        s = self.position_scale[frame]
        for g, sl in enumerate(self.layout.position_groups):
            scale[sl] = 1.0 / s
            shift[sl] = -self.position_offset[frame][g] / s
        gc = list(self.layout.gripper_channels)
        if gc:
            scale[gc] = 1.0 / self.gripper_scale
            shift[gc] = -self.gripper_offset / self.gripper_scale
        return scale, shift

    def _affine_like(self, frame: str, x: Any, inverse: bool) -> tuple[Any, Any]:
        key = (frame, inverse, str(x.dtype), str(x.device) if is_torch(x) else "np")
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        scale, shift = self.channel_affine(frame)
        if inverse:  # x = (x̃ − shift) / scale
            scale, shift = 1.0 / scale, -shift / scale
        pair: tuple[Any, Any]
        if is_torch(x):
            pair = (torch.as_tensor(scale, dtype=x.dtype, device=x.device), torch.as_tensor(shift, dtype=x.dtype, device=x.device))
        else:
            pair = (scale.astype(x.dtype), shift.astype(x.dtype))
        self._cache[key] = pair
        return pair

    def normalize(self, x: Array, frame: str, *, validate: bool = True) -> Array:
        """Actions (..., dim) in frame `frame` → normalized actions."""
        if validate:
            x = self._check(x, "x")
        scale, shift = self._affine_like(frame, x, inverse=False)
        return x * scale + shift

    def unnormalize(self, x: Array, frame: str, *, validate: bool = True) -> Array:
        """Normalized actions (..., dim) in frame `frame` → actions."""
        if validate:
            x = self._check(x, "x")
        scale, shift = self._affine_like(frame, x, inverse=True)
        return x * scale + shift

    def _check(self, x: Any, name: str) -> Any:
        x = as_array(x, name)
        if x.ndim < 1 or x.shape[-1] != self.layout.dim:
            raise ValueError(f"{name} must have shape (..., {self.layout.dim}), got {tuple(x.shape)}")
        check_finite(x, name)
        return x

    # ------------------------------------------------------------------ serialization
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (the checkpoint's normalizer.json)."""
        return {
            "schema_version": SCHEMA_VERSION,
            "layout": self.layout.to_dict(),
            "position_scale": dict(self.position_scale),
            "position_offset": {m: o.tolist() for m, o in self.position_offset.items()},
            "gripper_offset": self.gripper_offset.tolist(),
            "gripper_scale": self.gripper_scale.tolist(),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FrameNormalizer:
        if d.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(f"unknown FrameNormalizer schema_version {d.get('schema_version')!r} (expected {SCHEMA_VERSION})")
        try:
            return cls(
                ActionLayout.from_dict(d["layout"]),
                {str(m): float(s) for m, s in d["position_scale"].items()},
                {str(m): np.asarray(o, dtype=np.float64) for m, o in d["position_offset"].items()},
                np.asarray(d["gripper_offset"], dtype=np.float64),
                np.asarray(d["gripper_scale"], dtype=np.float64),
            )
        except KeyError as exc:
            raise ValueError(f"FrameNormalizer dict is missing {exc}") from exc

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Plain float64 tensors (for safetensors); the layout goes in `metadata()`."""
        sd: dict[str, torch.Tensor] = {
            "gripper_offset": torch.tensor(self.gripper_offset, dtype=torch.float64),
            "gripper_scale": torch.tensor(self.gripper_scale, dtype=torch.float64),
        }
        for m in self.frames:
            sd[f"position_scale.{m}"] = torch.tensor([self.position_scale[m]], dtype=torch.float64)
            sd[f"position_offset.{m}"] = torch.tensor(self.position_offset[m], dtype=torch.float64)
        return sd

    def metadata(self) -> dict[str, str]:
        return {_METADATA_KEY: json.dumps({"schema_version": SCHEMA_VERSION, "layout": self.layout.to_dict()})}

    @classmethod
    def from_state_dict(cls, layout: ActionLayout, sd: Mapping[str, torch.Tensor]) -> FrameNormalizer:
        frames = [k.split(".", 1)[1] for k in sd if k.startswith("position_scale.")]
        try:
            return cls(
                layout,
                {m: float(sd[f"position_scale.{m}"].reshape(-1)[0]) for m in frames},
                {m: sd[f"position_offset.{m}"].double().cpu().numpy() for m in frames},
                sd["gripper_offset"].double().cpu().numpy(),
                sd["gripper_scale"].double().cpu().numpy(),
            )
        except KeyError as exc:
            raise ValueError(f"normalizer state dict is missing {exc}") from exc

    def load_state_dict(self, sd: Mapping[str, torch.Tensor]) -> None:
        """Replace this normalizer's values (same layout) from `state_dict()` tensors."""
        other = FrameNormalizer.from_state_dict(self.layout, sd)
        self.position_scale, self.position_offset = other.position_scale, other.position_offset
        self.gripper_offset, self.gripper_scale = other.gripper_offset, other.gripper_scale
        self._cache.clear()

    def save(self, path: str | Path) -> None:
        """Write `state_dict()` as safetensors with the layout as JSON metadata."""
        from safetensors.torch import save_file

        save_file(self.state_dict(), str(path), metadata=self.metadata())

    @classmethod
    def load(cls, path: str | Path) -> FrameNormalizer:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            sd = {k: f.get_tensor(k) for k in f.keys()}
        if _METADATA_KEY not in meta:
            raise ValueError(f"{path} is not a FrameNormalizer file (no {_METADATA_KEY!r} metadata)")
        info = json.loads(meta[_METADATA_KEY])
        if info.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(f"{path}: unknown FrameNormalizer schema_version {info.get('schema_version')!r}")
        return cls.from_state_dict(ActionLayout.from_dict(info["layout"]), sd)


class NormalizedFrameOps:
    """Exact frame changes between *normalized* states / noise of two frames.

    With T = ᵐT_c (from `mof_core.frames.canonical_to_expert`, shape (..., n, 4, 4)):

        state_to_expert(x̃_c, T, m)     = N_m(𝒯(N_c⁻¹(x̃_c)))      (affine, see module docstring)
        noise_to_expert(ε̃_c, T, m)     = k R ε̃  on positions, R ε̃ on columns, grippers unchanged
        state_to_canonical(x̃_m, T, m)  and noise_to_canonical(ε̃_m, T, m): the exact inverses

    The stacked forms take T of shape (E, ..., n, 4, 4) (`stack_expert_transforms`) and a list of E
    expert names and work on all experts in one kernel call: inputs (..., H, dim) in, (E, ..., H,
    dim) out for *_to_experts; (E, ..., H, dim) in and out for *_to_canonical_stack.
    """

    def __init__(self, normalizer: FrameNormalizer, canonical: str) -> None:
        if canonical not in normalizer.position_scale:
            raise ValueError(f"canonical frame {canonical!r} is not in the normalizer ({', '.join(normalizer.frames)})")
        self.normalizer = normalizer
        self.layout = normalizer.layout
        self.canonical = canonical
        self._cache: dict[Any, Any] = {}

    # Per-group parameters: k_g (ratio of scales, 1 on rotation groups), offsets of the source and
    # target frames (0 on rotation groups) divided by the target scale.
    def _params(self, src: Sequence[str], dst: Sequence[str], like: Any) -> tuple[Any, ...]:
        key = (tuple(src), tuple(dst), str(like.dtype), str(like.device) if is_torch(like) else "np")
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        for m in (*src, *dst):
            if m not in self.normalizer.position_scale:
                raise ValueError(f"normalizer has no frame {m!r} (fitted frames: {', '.join(self.normalizer.frames)})")
        li = layout_index(self.layout)
        G = li.n_groups
        pos_of_group = np.cumsum(li.group_is_translational) - 1  # group -> position-group index
        E = len(dst)
        k = np.ones((E, G))
        o_src = np.zeros((E, G, 3))
        o_dst = np.zeros((E, G, 3))
        s = self.normalizer.position_scale
        for e, (a, b) in enumerate(zip(src, dst)):
            for g in range(G):
                if li.group_is_translational[g]:
                    p = pos_of_group[g]
                    k[e, g] = s[a] / s[b]
                    o_src[e, g] = self.normalizer.position_offset[a][p]
                    o_dst[e, g] = self.normalizer.position_offset[b][p]
        inv_s_dst = np.array([1.0 / s[b] for b in dst])[:, None, None] * li.group_is_translational[None, :, None]
        # b_g = (R o_src + t − o_dst) / s_dst  ⇒ keep o_src (rotated later) and scaled terms separately
        arrs = (k, o_src, inv_s_dst, o_dst * inv_s_dst)
        out: tuple[Any, ...]
        if is_torch(like):
            out = tuple(torch.as_tensor(a, dtype=like.dtype, device=like.device) for a in arrs)
        else:
            out = tuple(a.astype(like.dtype) for a in arrs)
        self._cache[key] = out
        return out

    def _affine(self, T: Any, src: Sequence[str], dst: Sequence[str], stacked: bool, state: bool) -> tuple[Any, Any]:
        """Per-group (M, b) of the normalized map src → dst for T = ᵈˢᵗT_ˢʳᶜ: M_g = k_g R_g and
        b_g = (R_g o_src,g + t_g − o_dst,g)/s_dst on translational groups; b is None for noise."""
        k, o_src, inv_s_dst, o_dst_s = self._params(src, dst, T)
        li = layout_index(self.layout)
        gi = _index_like(li.group_transform, T)
        R = T[..., :3, :3][..., gi, :, :]  # (E?, ..., G, 3, 3)
        extra = R.ndim - 3 - (1 if stacked else 0)  # batch dims between E and G

        def shaped(a: Any) -> Any:
            a = a if stacked else a[0]
            lead = a.shape[:1] if stacked else ()
            return a.reshape(*lead, *([1] * extra), *a.shape[(1 if stacked else 0):])

        M = R * shaped(k)[..., None, None]
        if not state:
            return M, None
        t = T[..., :3, 3][..., gi, :]
        o = shaped(o_src)
        b = ((R @ o[..., None])[..., 0] + t) * shaped(inv_s_dst) - shaped(o_dst_s)
        return M, b

    def _apply(self, x: Any, T: Any, src: Sequence[str], dst: Sequence[str], stacked: bool, state: bool, validate: bool) -> Any:
        if validate:
            x = _check_state(x, self.layout, "x")
            T = _check_transforms(T, self.layout, x, "T")
            if stacked and T.shape[0] != len(dst):
                raise ValueError(f"T has {T.shape[0]} stacked transforms for {len(dst)} experts")
        if is_torch(T) and T.dtype != x.dtype:
            T = T.to(x.dtype)
        M, b = self._affine(T, src, dst, stacked, state)
        return apply_vector_affine(x, self.layout, M, b)

    def plan(self, T: Array, experts: Sequence[str]) -> ExpertFramePlan:
        """Precompute, once per chunk, the four normalized maps between the canonical frame and the
        stacked experts (T: (E, ..., n, 4, 4) from `stack_expert_transforms`, validated here), so
        each denoising step costs one kernel call per direction."""
        experts = list(experts)
        T = as_array(T, "T")
        if T.ndim < 4 or T.shape[0] != len(experts):
            raise ValueError(f"T must have shape (E={len(experts)}, ..., n, 4, 4), got {tuple(T.shape)}")
        n = self.layout.n_transforms
        if tuple(T.shape[-3:]) != (n, 4, 4):
            raise ValueError(f"T must have shape (E, ..., {n}, 4, 4), got {tuple(T.shape)}")
        check_rigid(T, "T")
        Ti = invert_transforms(T)
        can = [self.canonical] * len(experts)
        return ExpertFramePlan(
            layout=self.layout,
            n_experts=len(experts),
            state_to_experts=self._affine(T, can, experts, True, True),
            noise_to_experts=self._affine(T, can, experts, True, False),
            state_to_canonical=self._affine(Ti, experts, can, True, True),
            noise_to_canonical=self._affine(Ti, experts, can, True, False),
        )

    # ------------------------------------------------------------------ one expert
    def state_to_expert(self, x: Array, T: Array, expert: str, *, validate: bool = True) -> Array:
        return self._apply(x, T, [self.canonical], [expert], False, True, validate)

    def noise_to_expert(self, eps: Array, T: Array, expert: str, *, validate: bool = True) -> Array:
        return self._apply(eps, T, [self.canonical], [expert], False, False, validate)

    def state_to_canonical(self, x: Array, T: Array, expert: str, *, validate: bool = True) -> Array:
        """Inverse of `state_to_expert` for the same T = ᵐT_c."""
        return self._apply(x, invert_transforms(T), [expert], [self.canonical], False, True, validate)

    def noise_to_canonical(self, eps: Array, T: Array, expert: str, *, validate: bool = True) -> Array:
        """Inverse of `noise_to_expert` for the same T = ᵐT_c: (s_m/s_c) Rᵀ ε̃ on positions."""
        return self._apply(eps, invert_transforms(T), [expert], [self.canonical], False, False, validate)

    # ------------------------------------------------------------------ stacked experts
    def states_to_experts(self, x: Array, T: Array, experts: Sequence[str], *, validate: bool = True) -> Array:
        """x̃_c (..., H, dim) and T (E, ..., n, 4, 4) → (E, ..., H, dim), expert e in frame experts[e]."""
        return self._apply(x, T, [self.canonical] * len(experts), list(experts), True, True, validate)

    def noises_to_experts(self, eps: Array, T: Array, experts: Sequence[str], *, validate: bool = True) -> Array:
        return self._apply(eps, T, [self.canonical] * len(experts), list(experts), True, False, validate)

    def noises_to_canonical(self, eps: Array, T: Array, experts: Sequence[str], *, validate: bool = True) -> Array:
        """ε̃ (E, ..., H, dim), expert e's prediction in its frame → (E, ..., H, dim) all in the
        canonical frame (fuse with Σ_e w_e out[e])."""
        return self._apply(eps, invert_transforms(T), list(experts), [self.canonical] * len(experts), True, False, validate)

    def states_to_canonical(self, x: Array, T: Array, experts: Sequence[str], *, validate: bool = True) -> Array:
        return self._apply(x, invert_transforms(T), list(experts), [self.canonical] * len(experts), True, True, validate)


@dataclass(frozen=True)
class ExpertFramePlan:
    """The normalized canonical ↔ expert maps of one chunk (from `NormalizedFrameOps.plan`), each a
    per-group (M, b). Inputs are not validated (the plan's transforms were, once)."""

    layout: ActionLayout
    n_experts: int
    state_to_experts: tuple[Any, Any]
    noise_to_experts: tuple[Any, Any]
    state_to_canonical: tuple[Any, Any]
    noise_to_canonical: tuple[Any, Any]

    def states_to_experts(self, x: Array) -> Array:
        """x̃_c (..., H, dim) → (E, ..., H, dim), the experts' inputs."""
        return apply_vector_affine(x, self.layout, *self.state_to_experts)

    def noises_to_experts(self, eps: Array) -> Array:
        """ε̃_c (..., H, dim) → (E, ..., H, dim), the per-expert targets of the auxiliary loss."""
        return apply_vector_affine(eps, self.layout, *self.noise_to_experts)

    def noises_to_canonical(self, eps: Array) -> Array:
        """Experts' predictions (E, ..., H, dim) → (E, ..., H, dim) in the canonical frame."""
        return apply_vector_affine(eps, self.layout, *self.noise_to_canonical)

    def states_to_canonical(self, x: Array) -> Array:
        return apply_vector_affine(x, self.layout, *self.state_to_canonical)
