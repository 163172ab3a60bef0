"""Dataset statistics → the frame-exact normalizer, and summary statistics of observations.

The normalizer is fitted on the training chunks exactly as the policy sees them: every chunk in
the base frame of its newest observation step (the sampler's ``action``), then re-expressed in
each frame the policy uses with the EE poses of that step
(`mof_core.normalizer.FrameNormalizer.fit_from_chunks`). All windows of the selected episodes
are used (``max_samples`` subsamples them evenly, for very large stores).

`observation_statistics` gives per-channel min / max / mean / std of the low-dimensional
observation keys (flattened per step), for reports and for policies that normalize
proprioception with them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mof_core.data.sampler import SequenceSampler
from mof_core.data.store import IMAGE_PREFIX
from mof_core.frames import FRAME_NAMES
from mof_core.normalizer import FrameNormalizer


def _sample_indices(n: int, max_samples: int | None) -> np.ndarray:
    if max_samples is None or max_samples >= n:
        return np.arange(n)
    if max_samples < 1:
        raise ValueError(f"max_samples must be >= 1, got {max_samples}")
    return np.unique(np.linspace(0, n - 1, max_samples).round().astype(np.int64))


def fit_normalizer(
    sampler: SequenceSampler,
    frames: Sequence[str],
    max_samples: int | None = None,
    position_scale_mode: str = "per_frame",
    progress: bool = False,
    canonical: str | None = None,
) -> FrameNormalizer:
    """The FrameNormalizer of the sampler's chunks in every frame of ``frames`` (``canonical``:
    the policy's canonical frame, needed by ``position_scale_mode="canonical"``)."""
    frames = tuple(dict.fromkeys(frames))  # unique, in order
    if not frames:
        raise ValueError("fit_normalizer needs at least one frame")
    unknown = [f for f in frames if f not in FRAME_NAMES]
    if unknown:
        raise ValueError(f"unknown frames {unknown}; known frames: {', '.join(FRAME_NAMES)}")
    idx = _sample_indices(len(sampler), max_samples)
    newest = sampler.obs_rows[idx, -1]
    ee_left = np.asarray(sampler.store.array("ee_left")[:], dtype=np.float64)[newest]
    ee_right = np.asarray(sampler.store.array("ee_right")[:], dtype=np.float64)[newest]
    # float32 storage rounding: re-orthonormalize so that frames' float64 rigidity check holds
    ee_left, ee_right = _reorthonormalize(ee_left), _reorthonormalize(ee_right)
    actions = sampler.actions_in_base_frame(idx).astype(np.float64)
    return FrameNormalizer.fit_from_chunks(
        sampler.layout, actions, ee_left, ee_right, frames,
        position_scale_mode=position_scale_mode, canonical=canonical, progress=progress,
    )


def _reorthonormalize(poses: np.ndarray) -> np.ndarray:
    """Nearest rotation (SVD) in every (…, 4, 4) pose; translation and last row kept."""
    out = poses.copy()
    u, _, vh = np.linalg.svd(poses[..., :3, :3])
    out[..., :3, :3] = u @ vh
    out[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return out


def observation_statistics(sampler: SequenceSampler, max_samples: int | None = None) -> dict[str, dict[str, Any]]:
    """{key: {min, max, mean, std}} (lists, per flattened channel) of the low-dim observation keys."""
    idx = _sample_indices(len(sampler), max_samples)
    rows = np.unique(sampler.obs_rows[idx].reshape(-1))
    out: dict[str, dict[str, Any]] = {}
    for key in sampler.keys:
        if key.startswith(IMAGE_PREFIX):
            continue
        values = np.asarray(sampler.store.array(key)[:], dtype=np.float64)[rows].reshape(rows.size, -1)
        out[key] = {
            "min": values.min(axis=0).tolist(),
            "max": values.max(axis=0).tolist(),
            "mean": values.mean(axis=0).tolist(),
            "std": values.std(axis=0).tolist(),
        }
    return out
