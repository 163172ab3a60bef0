"""Dataset statistics: the fitted normalizer puts every training chunk in [-1, 1] in every frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mof_core.data.sampler import SequenceSampler
from mof_core.data.stats import fit_normalizer, observation_statistics
from mof_core.data.synthetic import Fig1DatasetConfig, make_fig1_store
from mof_core.frames import action_to_frame


@pytest.fixture(scope="module")
def sampler(tmp_path_factory: pytest.TempPathFactory) -> SequenceSampler:
    path: Path = tmp_path_factory.mktemp("stats") / "fig1.zarr"
    store = make_fig1_store(path, Fig1DatasetConfig(n_episodes=6, episode_length=30, seed=3), progress=False)
    return SequenceSampler(store, n_obs_steps=2, horizon=8)


def test_normalized_chunks_lie_in_unit_box_in_every_frame(sampler: SequenceSampler) -> None:
    frames = ("base", "left", "right", "base_rel", "rel_traj")
    normalizer = fit_normalizer(sampler, frames)
    batch = sampler.batch(np.arange(len(sampler)))
    layout = sampler.layout
    pos = list(layout.position_groups)
    for frame in frames:
        # float32 poses, as the store holds them (frames checks rigidity at the dtype's tolerance)
        x = action_to_frame(batch["action"], frame, batch["ee_left"][:, -1], batch["ee_right"][:, -1], layout)
        z = normalizer.normalize(np.asarray(x, dtype=np.float64), frame)
        zp = np.concatenate([z[..., s] for s in pos], axis=-1)
        assert np.abs(zp).max() <= 1.0 + 1e-4, frame
        assert np.abs(zp).max() >= 0.99, frame  # the scale is tight: the extreme value reaches the box
        np.testing.assert_allclose(normalizer.unnormalize(z, frame), x, atol=1e-5)


def test_left_frame_needs_a_much_smaller_scale_on_fig1_data(sampler: SequenceSampler) -> None:
    # targets are fixed in the left EE frame: only the motion along the chunk remains there
    normalizer = fit_normalizer(sampler, ("base", "left"))
    assert normalizer.position_scale["left"] < 0.5 * normalizer.position_scale["base"]


def test_subsampling_and_refusals(sampler: SequenceSampler) -> None:
    sub = fit_normalizer(sampler, ("base",), max_samples=10)
    full = fit_normalizer(sampler, ("base",))
    assert sub.position_scale["base"] <= full.position_scale["base"] + 1e-12
    with pytest.raises(ValueError, match="unknown frames"):
        fit_normalizer(sampler, ("elbow",))
    with pytest.raises(ValueError, match="at least one frame"):
        fit_normalizer(sampler, ())


def test_observation_statistics_match_numpy(sampler: SequenceSampler) -> None:
    stats = observation_statistics(sampler)
    rows = np.unique(sampler.obs_rows)  # every step some window observes
    joint = np.asarray(sampler.store.array("joint_pos")[:], dtype=np.float64)[rows]
    np.testing.assert_allclose(stats["joint_pos"]["mean"], joint.mean(0), atol=1e-9)
    np.testing.assert_allclose(stats["joint_pos"]["std"], joint.std(0), atol=1e-9)
    assert len(stats["ee_left"]["min"]) == 16
