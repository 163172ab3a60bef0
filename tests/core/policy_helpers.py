"""Synthetic observation windows, action chunks and fitted normalizers for the policy tests.

Not a fixture file of fakes: the data are real rigid transforms and action chunks in the layout,
built so that the chunk has a known structure (a fixed motion in the left EE frame) that a
policy can learn.
"""

from __future__ import annotations

import numpy as np
import torch

from mof_core.frames import pose_to_vector
from mof_core.models.unet1d import ConditionalUnet1D
from mof_core.normalizer import FrameNormalizer
from mof_core.policy.config import PolicyConfig
from mof_core.rotation import axis_angle_to_matrix


def random_poses(rng: np.random.Generator, n: int, spread: float = 0.3, centre: tuple[float, float, float] = (0.5, 0.0, 1.0)) -> np.ndarray:
    """(n, 4, 4) rigid transforms: random rotations (angle ≤ π) and positions around `centre`."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = rng.uniform(0, np.pi, size=(n, 1))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = axis_angle_to_matrix(axis * angle)
    T[:, :3, 3] = np.asarray(centre) + rng.uniform(-spread, spread, size=(n, 3))
    return T


def left_frame_chunks(ee_left: np.ndarray, ee_right: np.ndarray, horizon: int, gripper_dim: int = 1) -> np.ndarray:
    """(n, horizon, 9·2 + 2g) base-frame chunks: each hand moves along its own x axis by 1 cm per
    step (a constant motion in each EE frame), grippers closed (1)."""
    n = ee_left.shape[0]
    out = []
    for k in range(1, horizon + 1):
        step = np.eye(4)
        step[0, 3] = 0.01 * k
        left = pose_to_vector(ee_left @ step)
        right = pose_to_vector(ee_right @ step)
        out.append(np.concatenate([left, right, np.ones((n, 2 * gripper_dim))], axis=-1))
    return np.stack(out, axis=1)


def make_batch(
    config: PolicyConfig, n: int, seed: int = 0, image_size: tuple[int, int] = (84, 84), n_points: int = 600,
    dtype: torch.dtype = torch.float32,
) -> dict[str, torch.Tensor]:
    """A training batch of `n` windows (obs keys of `config` and 'action'), float tensors of `dtype`."""
    rng = np.random.default_rng(seed)
    t = config.n_obs_steps
    ee_l = random_poses(rng, n * t).reshape(n, t, 4, 4)
    ee_r = random_poses(rng, n * t, centre=(0.5, -0.4, 1.0)).reshape(n, t, 4, 4)
    batch: dict[str, torch.Tensor] = {
        "ee_left": torch.tensor(ee_l, dtype=dtype),
        "ee_right": torch.tensor(ee_r, dtype=dtype),
        "gripper": torch.tensor(rng.uniform(0, 1, size=(n, t, config.gripper_obs_width)), dtype=dtype),
        "base_pose": torch.tensor(random_poses(rng, n * t, spread=2.0, centre=(0, 0, 0)).reshape(n, t, 4, 4), dtype=dtype),
        "joint_pos": torch.tensor(rng.normal(size=(n, t, config.joint_pos_dim)), dtype=dtype),
    }
    for obj in config.objects:
        batch[f"objects/{obj}"] = torch.tensor(random_poses(rng, n * t, spread=0.3, centre=(0.6, -0.2, 0.8)).reshape(n, t, 4, 4),
                                               dtype=dtype)
    for cam in config.vision.cameras:
        h, w = image_size if cam.crop is None or cam.crop[0] <= image_size[0] else cam.crop
        batch[f"images/{cam.name}"] = torch.tensor(rng.integers(0, 256, size=(n, t, h, w, 3)), dtype=torch.uint8)
    if config.pointcloud.enabled:
        batch[f"points/{config.pointcloud.camera}"] = torch.tensor(rng.normal(size=(n, t, n_points, 3)), dtype=dtype)
    layout = config.action_layout
    chunk = left_frame_chunks(ee_l[:, -1], ee_r[:, -1], config.horizon, layout.gripper_dim)
    if layout.points:  # look-at point: 1 m in front of the base
        look = np.tile(np.array([1.0, 0.0, 1.2]), (n, config.horizon, 1))
        chunk = np.concatenate([chunk, look], axis=-1)
    batch["action"] = torch.tensor(chunk, dtype=dtype)
    keep = set(config.obs_keys) | {"action"}
    return {k: v for k, v in batch.items() if k in keep}


def fit_normalizer(config: PolicyConfig, n: int = 256, seed: int = 123) -> FrameNormalizer:
    batch = make_batch(config.replace(vision={"cameras": []}, pointcloud={"enabled": False}), n, seed, dtype=torch.float64)
    return FrameNormalizer.fit_from_chunks(
        config.action_layout, batch["action"].numpy(), batch["ee_left"][:, -1].numpy(), batch["ee_right"][:, -1].numpy(),
        config.frames_needed,
    )


def obs_of(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v for k, v in batch.items() if k != "action"}


def randomize_(module: torch.nn.Module, std: float = 0.05, seed: int = 0) -> torch.nn.Module:
    """Fill every parameter with N(0, std²) (zero-initialised layers would make comparisons
    between two execution paths trivial)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)
    return module


def perturbed_unet_experts(n: int = 4, seed: int = 0, **kw: object) -> list[ConditionalUnet1D]:
    """n `ConditionalUnet1D` experts of one small architecture (overridable by ``kw``), every
    parameter moved away from its init (GroupNorm affine 1/0, zero biases) so every term of the
    computation matters when two executions of them are compared."""
    torch.manual_seed(seed)
    args: dict[str, object] = {"input_dim": 20, "global_cond_dim": 24, "diffusion_step_embed_dim": 16,
                               "down_dims": (16, 32, 64), "kernel_size": 5, "n_groups": 8}
    args.update(kw)
    nets = [ConditionalUnet1D(**args) for _ in range(n)]  # type: ignore[arg-type]
    with torch.no_grad():
        for net in nets:
            for p in net.parameters():
                p.add_(torch.randn_like(p) * 0.1)
    return nets
