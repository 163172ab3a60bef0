"""Offline action error of a policy: predicted chunks against the demonstration chunks.

For every window (observations o, demonstration chunk a, both as the sequence sampler gives them:
the chunk in the base frame of the newest observation step) the policy samples â =
predict_action(o) with a seeded generator, and for each arm and chunk step k

    e_pos(k) = ‖p̂_k − p_k‖₂                                     (m)
    e_rot(k) = ∠(GS(ĉ¹_k, ĉ²_k), R_k) = arccos((tr(R̂ᵀR) − 1)/2)   (rad, Gram-Schmidt decoding)

The reported numbers are means over windows, arms and chunk steps (and per arm), plus the
error of the gripper channels (mean absolute).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from mof_core.data.sampler import SequenceSampler
from mof_core.rotation import col6_to_matrix, rotation_angle_between


@dataclass
class ActionError:
    position_error_m: float
    rotation_error_rad: float
    gripper_error: float
    per_arm_position_error_m: dict[str, float]
    per_arm_rotation_error_rad: dict[str, float]
    n_windows: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def chunk_errors(pred: np.ndarray, target: np.ndarray, layout: Any) -> dict[str, np.ndarray]:
    """Per-arm errors of predicted vs target chunks (..., H, D): {"pos": (..., H, arms),
    "rot": (..., H, arms), "grip": (..., H, gripper channels)} (see the module docstring)."""
    pred = np.asarray(pred, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if pred.shape != target.shape or pred.shape[-1] != layout.dim:
        raise ValueError(f"pred {pred.shape} and target {target.shape} must have one shape (..., H, {layout.dim})")
    pos, rot = [], []
    for arm in layout.arms:
        pos.append(np.linalg.norm(pred[..., arm.position] - target[..., arm.position], axis=-1))
        r_hat = col6_to_matrix(np.concatenate([pred[..., arm.rot_col1], pred[..., arm.rot_col2]], -1))
        r = col6_to_matrix(np.concatenate([target[..., arm.rot_col1], target[..., arm.rot_col2]], -1))
        rot.append(rotation_angle_between(r_hat, r))
    grip = np.abs(pred[..., list(layout.gripper_channels)] - target[..., list(layout.gripper_channels)])
    return {"pos": np.stack(pos, -1), "rot": np.stack(rot, -1), "grip": grip}


def window_indices(n: int, max_windows: int | None) -> np.ndarray:
    """Evenly spread window indices (all of them when max_windows is None or ≥ n)."""
    if max_windows is None or max_windows >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_windows).round().astype(np.int64))


@torch.no_grad()
def evaluate_action_error(
    policy: Any,
    sampler: SequenceSampler,
    indices: Sequence[int] | np.ndarray | None = None,
    seed: int = 0,
    batch_size: int = 64,
    device: str | torch.device = "cpu",
    progress: bool = False,
) -> ActionError:
    """Mean action error of ``policy`` on the sampler's windows ``indices`` (see module doc).

    The generator is re-seeded per batch (``seed + batch index``), so the result depends only on
    the weights, the windows and the seed.
    """
    layout = sampler.layout
    idx = np.arange(len(sampler)) if indices is None else np.asarray(indices, dtype=np.int64)
    if idx.size == 0:
        raise ValueError("no windows to evaluate")
    keys = tuple(policy.config.obs_keys)
    missing = [k for k in keys if k not in sampler.keys]
    if missing:
        raise ValueError(f"the sampler does not provide the observation keys {missing} the policy uses")
    was_training = getattr(policy, "training", False)
    if hasattr(policy, "eval"):
        policy.eval()
    pos, rot, grip = [], [], []
    starts = range(0, idx.size, batch_size)
    for b, start in enumerate(tqdm(starts, desc="eval", disable=not progress)):
        batch = sampler.batch(idx[start:start + batch_size])
        obs = {}
        for k in keys:
            t = torch.from_numpy(np.ascontiguousarray(batch[k]))
            obs[k] = (t.float() if t.is_floating_point() else t).to(device)
        gen = torch.Generator(device="cpu").manual_seed(seed * 1_000_003 + b)
        out = policy.predict_action(obs, generator=gen)
        pred = out.actions.detach().cpu().double().numpy()
        err = chunk_errors(pred, batch["action"], layout)
        pos.append(err["pos"])
        rot.append(err["rot"])
        grip.append(err["grip"])
    if was_training and hasattr(policy, "train"):
        policy.train()
    p, r, g = np.concatenate(pos), np.concatenate(rot), np.concatenate(grip)
    names = [a.name for a in layout.arms]
    return ActionError(
        position_error_m=float(p.mean()),
        rotation_error_rad=float(r.mean()),
        gripper_error=float(g.mean()) if g.size else 0.0,
        per_arm_position_error_m={n: float(p[..., i].mean()) for i, n in enumerate(names)},
        per_arm_rotation_error_rad={n: float(r[..., i].mean()) for i, n in enumerate(names)},
        n_windows=int(idx.size),
    )
