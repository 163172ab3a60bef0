"""Sequence sampler: (observation history, action chunk) training samples from an episode store.

A sample is anchored at a time step t of one episode (t is the *newest observation step*):

    observations  o[t − T_obs + 1], …, o[t]          (T_obs = n_obs_steps, oldest first)
    action chunk  a[t], a[t + 1], …, a[t + H − 1]    (H = horizon)

Indices outside the episode are clamped to its first / last step (Diffusion Policy's edge
padding: the robot was at rest before the episode and holds its last target after it). Anchors
run over t = 0 … L − 1 − (H − 1 − pad_after), so a chunk has at most ``pad_after`` padded
steps at its end (default H/2 − 1, Diffusion Policy's ``n_action_steps − 1`` when the first
half of a chunk is executed).

Frames. The store holds actions as absolute targets in the odometry frame; the policy predicts
them in the base frame of the newest observation step, which is also the frame of the
ActionChunk message. With ``ᵒT_b = base_pose[t]`` (base in odometry) every 3-vector group of
every chunk step is re-expressed as

    position / point  p_b = ᵒR_bᵀ (p_o − ᵒt_b)
    rotation column   c_b = ᵒR_bᵀ c_o
    gripper           g   unchanged

(`express_in_frame`). Observations are returned as stored (EE poses and object poses
``objects/<name>`` in the base frame of their own step, base_pose in odometry), exactly what
``policy_node`` hands the policy at run time; the policy brings older steps into the newest base
frame itself (`mof_core.frames.express_proprio`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mof_core.data.store import IMAGE_PREFIX, EpisodeStore
from mof_core.frames import invert_transforms, transform_state


def express_in_frame(actions: np.ndarray, frame_pose: np.ndarray, layout: Any) -> np.ndarray:
    """Re-express actions given in frame o in the frame F whose pose in o is ``frame_pose`` (ᵒT_F).

    actions (..., H, D) and frame_pose (..., 4, 4) with the same leading dims; returns float64
    (..., H, D) with p ↦ Rᵀ(p − t), c ↦ Rᵀc, gripper unchanged (see the module docstring): the
    operator 𝒯 of `mof_core.frames` for ᶠT_o = (ᵒT_F)⁻¹, the same for every arm (and point).
    """
    actions = np.asarray(actions, dtype=np.float64)
    frame_pose = np.asarray(frame_pose, dtype=np.float64)
    if actions.shape[-1] != layout.dim:
        raise ValueError(f"actions have {actions.shape[-1]} channels, the layout has {layout.dim}")
    if frame_pose.shape[-2:] != (4, 4) or frame_pose.shape[:-2] != actions.shape[:-2]:
        raise ValueError(f"frame_pose shape {frame_pose.shape} does not match actions {actions.shape} (need (..., 4, 4))")
    inverse = invert_transforms(frame_pose)
    per_slot = np.repeat(inverse[..., None, :, :], layout.n_transforms, axis=-3)
    # float32 poses of the store passed its rigidity check (1e-3) when written; float64's 1e-8
    # tolerance in frames would refuse their rounding, so the shape checks above are the edge.
    return transform_state(actions, per_slot, layout, validate=False)


class SequenceSampler:
    """All (observation history, action chunk) windows of a set of episodes of a store.

    Low-dimensional arrays are loaded into memory once; images are read from the store per
    sample (or cached in memory with ``cache_images=True``). ``keys`` are the observation keys
    to return (default: every key of the store but ``action``).
    """

    def __init__(
        self,
        store: EpisodeStore,
        n_obs_steps: int = 2,
        horizon: int = 16,
        keys: Sequence[str] | None = None,
        episodes: Sequence[int] | None = None,
        pad_after: int | None = None,
        cache_images: bool = False,
    ) -> None:
        if n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        pad_after = horizon // 2 - 1 if pad_after is None else int(pad_after)
        if not 0 <= pad_after <= horizon - 1:
            raise ValueError(f"pad_after must lie in [0, horizon - 1 = {horizon - 1}], got {pad_after}")
        if store.n_episodes == 0:
            raise ValueError(f"episode store {store.path} has no episodes")
        self.store = store
        self.layout = store.layout
        self.n_obs_steps = int(n_obs_steps)
        self.horizon = int(horizon)
        self.pad_after = pad_after
        available = [k for k in store.keys if k != "action"]
        self.keys = tuple(available if keys is None else keys)
        missing = [k for k in self.keys if k not in available]
        if missing:
            raise ValueError(f"observation keys {missing} are not in the store (it has {available})")
        if episodes is None:
            episodes = range(store.n_episodes)
        self.episodes = tuple(int(e) for e in episodes)
        if not self.episodes:
            raise ValueError("no episodes selected")

        self._lowdim: dict[str, np.ndarray] = {}
        for key in {"action", "base_pose", *[k for k in self.keys if not k.startswith(IMAGE_PREFIX)]}:
            self._lowdim[key] = np.asarray(store.array(key)[:], dtype=np.float32)
        self._images: dict[str, Any] = {}
        for key in self.keys:
            if key.startswith(IMAGE_PREFIX):
                self._images[key] = np.asarray(store.array(key)[:]) if cache_images else store.array(key)

        obs_rows, act_rows = [], []
        obs_offsets = np.arange(-self.n_obs_steps + 1, 1)
        act_offsets = np.arange(self.horizon)
        min_real = self.horizon - self.pad_after  # real (unpadded) steps every chunk keeps
        for e in self.episodes:
            sl = store.episode_slice(e)
            length = sl.stop - sl.start
            anchors = np.arange(0, max(1, length - min_real + 1))
            obs_rows.append(sl.start + np.clip(anchors[:, None] + obs_offsets, 0, length - 1))
            act_rows.append(sl.start + np.clip(anchors[:, None] + act_offsets, 0, length - 1))
        #: (N, T_obs) and (N, H) global row indices of every sample.
        self.obs_rows = np.concatenate(obs_rows).astype(np.int64)
        self.action_rows = np.concatenate(act_rows).astype(np.int64)

    def __len__(self) -> int:
        return int(self.obs_rows.shape[0])

    def actions_in_base_frame(self, indices: np.ndarray) -> np.ndarray:
        """(len(indices), H, D) float32: the chunks in the base frame of their newest obs step."""
        newest = self.obs_rows[indices, -1]
        chunk = self._lowdim["action"][self.action_rows[indices]]
        return express_in_frame(chunk, self._lowdim["base_pose"][newest], self.layout).astype(np.float32)

    def batch(self, indices: Sequence[int] | np.ndarray) -> dict[str, np.ndarray]:
        """Samples ``indices`` stacked: obs keys (B, T_obs, ...) and ``action`` (B, H, D)."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.ndim != 1:
            raise ValueError(f"indices must be 1-D, got shape {idx.shape}")
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"sample indices must lie in [0, {len(self)}), got {idx.min()}..{idx.max()}")
        rows = self.obs_rows[idx]
        out: dict[str, np.ndarray] = {}
        for key in self.keys:
            if key in self._images:
                src = self._images[key]
                flat = rows.reshape(-1)
                if isinstance(src, np.ndarray):
                    imgs = src[flat]
                else:  # zarr: read the frames one chunk each, in sorted order
                    order = np.argsort(flat)
                    imgs = np.empty((flat.size, *src.shape[1:]), dtype=np.uint8)
                    imgs[order] = src.get_orthogonal_selection(flat[order])
                out[key] = imgs.reshape(*rows.shape, *imgs.shape[1:])
            else:
                out[key] = self._lowdim[key][rows]
        out["action"] = self.actions_in_base_frame(idx)
        return out

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        """One sample: obs keys (T_obs, ...) and ``action`` (H, D)."""
        return {k: v[0] for k, v in self.batch([i]).items()}
