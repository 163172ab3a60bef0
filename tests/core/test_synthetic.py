"""The Fig. 1 synthetic dataset: chunks are constant in the left EE frame, spread in the base frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mof_core.action_space import ActionLayout
from mof_core.data.pose_channels import action_to_poses, poses_to_action
from mof_core.data.sampler import SequenceSampler, express_in_frame
from mof_core.data.synthetic import (
    Fig1DatasetConfig,
    generate_episode,
    make_fig1_store,
    right_offset,
    screw_increment,
)


@pytest.fixture(scope="module")
def store_and_config(tmp_path_factory: pytest.TempPathFactory):
    config = Fig1DatasetConfig(n_episodes=5, episode_length=25, seed=11)
    path: Path = tmp_path_factory.mktemp("fig1") / "fig1.zarr"
    return make_fig1_store(path, config, progress=False), config


def test_chunk_in_left_frame_is_the_fixed_screw_motion(store_and_config) -> None:
    store, config = store_and_config
    horizon = 6
    sampler = SequenceSampler(store, n_obs_steps=2, horizon=horizon, pad_after=0)
    batch = sampler.batch(np.arange(len(sampler)))
    in_left = express_in_frame(batch["action"], batch["ee_left"][:, -1], store.layout)
    delta, offset = screw_increment(config), right_offset(config)
    powers = [np.linalg.matrix_power(delta, k + 1) for k in range(horizon)]
    want = poses_to_action(store.layout, [np.stack(powers), np.stack(powers) @ offset], np.ones((horizon, 2)))
    np.testing.assert_allclose(in_left, np.broadcast_to(want, in_left.shape), atol=2e-5)
    # ...while in the base frame the same chunks are spread over the workspace
    positions = batch["action"][:, :, 0:3]
    assert positions.std(axis=0).min() > 0.1
    rot_cols = batch["action"][:, 0, 3:9]
    assert rot_cols.std(axis=0).min() > 0.2


def test_observations_follow_the_commanded_targets(store_and_config) -> None:
    store, _ = store_and_config
    layout = store.layout
    ep = store.episode(2)
    left_target, right_target = action_to_poses(layout, ep["action"][:-1])  # odometry frame
    np.testing.assert_allclose(ep["base_pose"][1:] @ ep["ee_left"][1:], left_target, atol=2e-5)
    np.testing.assert_allclose(ep["base_pose"][1:] @ ep["ee_right"][1:], right_target, atol=2e-5)
    assert store.attrs["task"] == "fig1_left_frame" and store.cameras == ()


def test_episodes_are_seeded() -> None:
    layout = ActionLayout.bimanual()
    a = generate_episode(Fig1DatasetConfig(seed=1), 0, layout)
    b = generate_episode(Fig1DatasetConfig(seed=1), 0, layout)
    c = generate_episode(Fig1DatasetConfig(seed=2), 0, layout)
    d = generate_episode(Fig1DatasetConfig(seed=1), 1, layout)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.allclose(a["ee_left"], c["ee_left"]) and not np.allclose(a["ee_left"], d["ee_left"])


@pytest.mark.parametrize("kwargs", [{"n_episodes": 0}, {"episode_length": 1}, {"rotation_spread": 4.0},
                                    {"position_spread": -1.0}, {"joint_dim": 0}])
def test_bad_config_is_refused(kwargs) -> None:
    with pytest.raises(ValueError):
        Fig1DatasetConfig(**kwargs)
