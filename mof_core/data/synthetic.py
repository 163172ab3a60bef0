"""The synthetic dataset of the paper's Fig. 1: targets fixed in the left EE frame, EE poses
spread in the base frame.

Per episode (rng seeded with ``seed + episode``):

* the base starts at a random planar pose ``B(0)`` in the odometry frame and drives with a
  constant random planar twist, ``B(t+1) = B(t) · exp(v)``;
* the left hand starts at a pose spread widely in the base frame,
  ``ᵇT_l(0) = (Rot(axis, angle ≤ rotation_spread), p_nominal + U(±position_spread))``, and then
  moves in the odometry frame by one fixed screw increment per step, ``W_l(t+1) = W_l(t) · Δ``
  (Δ: ``step_translation`` along the hand's x axis, ``step_rotation`` about its z axis);
* the right hand is rigidly attached to the left one (a carried object),
  ``W_r(t) = W_l(t) · X``;
* the action at step t is the next pose of both hands, ``a(t) = (W_l(t+1), W_r(t+1), g)``,
  absolute in the odometry frame (the store's convention), grippers closed (g = 1).

Then, in the left EE frame of the newest observation step t, the chunk is the *same for every
sample* (``Δ^(k+1)`` and ``Δ^(k+1) X``, k = 0 … H−1, up to end-of-episode padding), while in
the base frame it is ``ᵇT_l(t) Δ^(k+1)``: spread over the workspace by the hand pose. A
left-frame policy only has to learn a constant; a base-frame one has to learn how the chunk
rotates and moves with the hand. This is the situation Fig. 1 of the paper illustrates.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mof_core.action_space import ActionLayout
from mof_core.data.pose_channels import poses_to_action
from mof_core.data.store import EpisodeStore
from mof_core.rotation import axis_angle_to_matrix


@dataclass
class Fig1DatasetConfig:
    """Parameters of the synthetic Fig. 1 dataset (lengths in m, angles in rad)."""

    n_episodes: int = 64
    episode_length: int = 40
    seed: int = 0
    position_spread: float = 0.25
    rotation_spread: float = 1.5
    nominal_position: tuple[float, float, float] = (0.45, 0.2, 0.9)
    base_spread: float = 2.0
    #: per-step base motion (m, rad): small, so the hands stay within reach in the base frame
    base_speed: float = 0.005
    base_yaw_rate: float = 0.01
    step_translation: float = 0.02
    step_rotation: float = 0.05
    #: right hand in the left hand's frame: translation (m) and rotation (axis-angle, rad).
    right_offset_translation: tuple[float, float, float] = (0.0, -0.4, 0.0)
    right_offset_rotation: tuple[float, float, float] = (np.pi, 0.0, 0.0)
    joint_dim: int = 2

    def __post_init__(self) -> None:
        if self.n_episodes < 1 or self.episode_length < 2:
            raise ValueError(f"need n_episodes >= 1 and episode_length >= 2, got {self.n_episodes}, {self.episode_length}")
        if self.position_spread < 0 or self.rotation_spread < 0 or self.base_spread < 0:
            raise ValueError("spreads must be >= 0")
        if self.rotation_spread > np.pi:
            raise ValueError(f"rotation_spread must be <= pi, got {self.rotation_spread}")
        if self.joint_dim < 1:
            raise ValueError(f"joint_dim must be >= 1, got {self.joint_dim}")
        self.nominal_position = tuple(float(v) for v in self.nominal_position)  # type: ignore[assignment]
        self.right_offset_translation = tuple(float(v) for v in self.right_offset_translation)  # type: ignore[assignment]
        self.right_offset_rotation = tuple(float(v) for v in self.right_offset_rotation)  # type: ignore[assignment]


def se3(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The 4×4 rigid transform (R, t)."""
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def screw_increment(config: Fig1DatasetConfig) -> np.ndarray:
    """Δ: the per-step motion of the left hand in its own frame."""
    return se3(axis_angle_to_matrix(np.array([0.0, 0.0, config.step_rotation])),
               np.array([config.step_translation, 0.0, 0.0]))


def right_offset(config: Fig1DatasetConfig) -> np.ndarray:
    """X: the right hand's pose in the left hand's frame."""
    return se3(axis_angle_to_matrix(np.array(config.right_offset_rotation)), np.array(config.right_offset_translation))


def _planar(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return se3(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([x, y, 0.0]))


def generate_episode(config: Fig1DatasetConfig, index: int, layout: ActionLayout) -> dict[str, np.ndarray]:
    """Episode ``index`` as a dict of the store's keys (see the module docstring)."""
    rng = np.random.default_rng([config.seed, index])
    length = config.episode_length
    base_x, base_y = rng.uniform(-config.base_spread, config.base_spread, size=2)
    base0 = _planar(base_x, base_y, rng.uniform(-np.pi, np.pi))
    base_step = _planar(config.base_speed * rng.uniform(-1, 1), config.base_speed * rng.uniform(-1, 1),
                        config.base_yaw_rate * rng.uniform(-1, 1))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.0, config.rotation_spread)
    left_in_base0 = se3(axis_angle_to_matrix(axis * angle),
                        np.array(config.nominal_position) + rng.uniform(-config.position_spread, config.position_spread, 3))
    delta, offset = screw_increment(config), right_offset(config)

    base = [base0]
    left_world = [base0 @ left_in_base0]
    for _ in range(length):  # one extra step: the action of the last step is the pose after it
        base.append(base[-1] @ base_step)
        left_world.append(left_world[-1] @ delta)
    base_arr = np.stack(base)
    left_w = np.stack(left_world)
    right_w = left_w @ offset
    base_inv = np.linalg.inv(base_arr)
    grippers = np.ones((length, layout.n_arms * layout.gripper_dim))
    action = poses_to_action(layout, [left_w[1:], right_w[1:]], grippers)
    return {
        "action": action,
        "ee_left": (base_inv @ left_w)[:length],
        "ee_right": (base_inv @ right_w)[:length],
        "gripper": grippers.copy(),
        "base_pose": base_arr[:length],
        "joint_pos": 0.1 * rng.normal(size=(length, config.joint_dim)),
    }


def make_fig1_store(path: str | Path, config: Fig1DatasetConfig | None = None, overwrite: bool = False,
                    progress: bool = True) -> EpisodeStore:
    """Write the synthetic Fig. 1 dataset as a low-dimensional episode store at ``path``."""
    config = config or Fig1DatasetConfig()
    layout = ActionLayout.bimanual(gripper_dim=1)
    store = EpisodeStore.create(path, layout, cameras=(), action_dt=0.2, robot_model="synthetic",
                                task="fig1_left_frame", overwrite=overwrite)
    for i in tqdm(range(config.n_episodes), desc="fig1 episodes", disable=not progress):
        store.add_episode(generate_episode(config, i, layout), seed=config.seed * 100003 + i, success=True)
    return store
