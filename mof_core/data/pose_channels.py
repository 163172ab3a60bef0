"""Between per-arm SE(3) poses and the channels of an ``ActionLayout`` action vector.

For arm i with pose T = (R, p) and gripper command g the channels are
``[p, R[:, 0], R[:, 1], …, g]`` at the slices ``layout.arms[i]`` names (column-6D rotation,
Sec. 3.3 of the paper). Decoding a (possibly imperfect) prediction back to a rotation uses
Gram-Schmidt (`mof_core.rotation.col6_to_matrix`): only for clean outputs, never inside the
denoising loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mof_core.rotation import col6_to_matrix


def poses_to_action(layout: Any, arm_poses: Sequence[np.ndarray], grippers: np.ndarray,
                    points: Sequence[np.ndarray] = ()) -> np.ndarray:
    """Arm poses (one (..., 4, 4) array per arm, in ``layout.arms`` order), grippers
    (..., n_arms · g) in arm order, and points ((..., 3) each) → actions (..., D) float64."""
    if len(arm_poses) != layout.n_arms:
        raise ValueError(f"need {layout.n_arms} arm poses, got {len(arm_poses)}")
    if len(points) != len(layout.points):
        raise ValueError(f"need {len(layout.points)} points, got {len(points)}")
    poses = [np.asarray(p, dtype=np.float64) for p in arm_poses]
    lead = poses[0].shape[:-2]
    grippers = np.asarray(grippers, dtype=np.float64)
    g = layout.gripper_dim
    if grippers.shape != (*lead, layout.n_arms * g):
        raise ValueError(f"grippers must have shape {(*lead, layout.n_arms * g)}, got {grippers.shape}")
    out = np.zeros((*lead, layout.dim))
    for i, (arm, pose) in enumerate(zip(layout.arms, poses)):
        if pose.shape != (*lead, 4, 4):
            raise ValueError(f"pose of arm {arm.name!r} has shape {pose.shape}, expected {(*lead, 4, 4)}")
        out[..., arm.position] = pose[..., :3, 3]
        out[..., arm.rot_col1] = pose[..., :3, 0]
        out[..., arm.rot_col2] = pose[..., :3, 1]
        out[..., arm.gripper] = grippers[..., i * g:(i + 1) * g]
    for pt, value in zip(layout.points, points):
        out[..., pt.position] = np.asarray(value, dtype=np.float64)
    return out


def action_to_poses(layout: Any, actions: np.ndarray) -> list[np.ndarray]:
    """Actions (..., D) → one (..., 4, 4) pose per arm, rotations through Gram-Schmidt."""
    actions = np.asarray(actions, dtype=np.float64)
    if actions.shape[-1] != layout.dim:
        raise ValueError(f"actions have {actions.shape[-1]} channels, the layout has {layout.dim}")
    poses = []
    for arm in layout.arms:
        pose = np.zeros((*actions.shape[:-1], 4, 4))
        pose[..., 3, 3] = 1.0
        d6 = np.concatenate([actions[..., arm.rot_col1], actions[..., arm.rot_col2]], axis=-1)
        pose[..., :3, :3] = col6_to_matrix(d6)
        pose[..., :3, 3] = actions[..., arm.position]
        poses.append(pose)
    return poses
