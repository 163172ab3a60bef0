"""SequenceSampler: windows, edge padding, and the base-frame re-expression of action chunks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mof_core.action_space import ActionLayout
from mof_core.data.pose_channels import action_to_poses, poses_to_action
from mof_core.data.sampler import SequenceSampler, express_in_frame
from mof_core.data.store import EpisodeStore
from mof_core.rotation import axis_angle_to_matrix


def _pose(rng: np.random.Generator) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = axis_angle_to_matrix(rng.normal(size=3))
    out[:3, 3] = rng.normal(size=3)
    return out


def _world_store(path: Path, lengths: tuple[int, ...], cameras=()) -> tuple[EpisodeStore, list[dict]]:
    """Episodes whose action rows are known odometry-frame poses (so base-frame chunks can be
    checked against 4x4 matrix algebra); the time index is written into the gripper channel."""
    rng = np.random.default_rng(7)
    layout = ActionLayout.bimanual()
    store = EpisodeStore.create(path, layout, cameras=cameras, image_size=(4, 4))
    truth = []
    for e, length in enumerate(lengths):
        base = np.stack([_pose(rng) for _ in range(length)])
        left = np.stack([_pose(rng) for _ in range(length)])
        right = np.stack([_pose(rng) for _ in range(length)])
        step = np.arange(length, dtype=np.float64) + 1000 * e
        ep = {
            "action": poses_to_action(layout, [left, right], np.stack([step, -step], -1)),
            "ee_left": np.stack([_pose(rng) for _ in range(length)]),
            "ee_right": np.stack([_pose(rng) for _ in range(length)]),
            "gripper": np.stack([step, step], -1),
            "base_pose": base,
            "joint_pos": step[:, None],
        }
        for cam in cameras:
            ep[f"images/{cam}"] = (np.arange(length)[:, None, None, None] + 10 * e + np.zeros((1, 4, 4, 3))).astype(np.uint8)
        store.add_episode(ep, seed=e)
        truth.append({"base": base, "left": left, "right": right})
    return store, truth


def test_windows_pad_at_episode_edges_and_never_cross_episodes(tmp_path: Path) -> None:
    store, _ = _world_store(tmp_path / "s.zarr", (12, 5, 20))
    sampler = SequenceSampler(store, n_obs_steps=2, horizon=8, pad_after=3)
    # anchors t = 0 .. L - (H - pad_after); a too-short episode keeps one anchor
    assert len(sampler) == (12 - 5 + 1) + 1 + (20 - 5 + 1)
    batch = sampler.batch(np.arange(len(sampler)))
    step = batch["joint_pos"][..., 0]  # (N, T_obs): 1000·episode + time index
    episode = (step // 1000).astype(int)
    assert np.all(episode[:, 0] == episode[:, 1])
    t = step % 1000
    # the first sample of every episode repeats step 0 for the missing older observation
    firsts = np.flatnonzero(np.r_[True, episode[1:, 1] != episode[:-1, 1]])
    np.testing.assert_array_equal(t[firsts], 0)
    # otherwise consecutive observation steps
    others = np.setdiff1d(np.arange(len(sampler)), firsts)
    np.testing.assert_array_equal(t[others, 1] - t[others, 0], 1)
    # the chunk starts at the newest observation step and pads with the last action
    chunk_t = batch["action"][..., 18]  # left gripper channel carries the time index
    np.testing.assert_array_equal(chunk_t[:, 0], step[:, 1])
    lengths = np.array([12, 5, 20])[episode[:, 1]]
    expected = np.minimum(step[:, 1:2] + np.arange(8), 1000 * episode[:, 1:2] + lengths[:, None] - 1)
    np.testing.assert_array_equal(chunk_t, expected)
    n_padded = (np.diff(chunk_t, axis=1) == 0).sum(axis=1)
    assert n_padded[lengths > 8].max() == 3  # never more than pad_after padded steps


def test_chunk_is_in_the_base_frame_of_the_newest_observation(tmp_path: Path) -> None:
    store, truth = _world_store(tmp_path / "s.zarr", (9, 11))
    layout = store.layout
    sampler = SequenceSampler(store, n_obs_steps=2, horizon=4, pad_after=0)
    for i in range(len(sampler)):
        sample = sampler[i]
        e = int(sample["joint_pos"][-1, 0] // 1000)
        t = int(sample["joint_pos"][-1, 0] % 1000)
        base_inv = np.linalg.inv(truth[e]["base"][t].astype(np.float32).astype(np.float64))
        left, right = action_to_poses(layout, sample["action"])
        for k in range(4):
            want_l = base_inv @ truth[e]["left"][t + k]
            want_r = base_inv @ truth[e]["right"][t + k]
            np.testing.assert_allclose(left[k], want_l, atol=2e-5)
            np.testing.assert_allclose(right[k], want_r, atol=2e-5)
    # observations are returned as stored
    np.testing.assert_allclose(sampler[3]["base_pose"][-1], store.array("base_pose")[3], atol=0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_express_in_frame_matches_matrix_algebra_and_inverts(seed: int) -> None:
    rng = np.random.default_rng(seed)
    layout = ActionLayout.real()
    left = np.stack([_pose(rng) for _ in range(3)])
    right = np.stack([_pose(rng) for _ in range(3)])
    point = rng.normal(size=(3, 3))
    grip = rng.normal(size=(3, 2))
    x = poses_to_action(layout, [left, right], grip, points=[point])
    frame = _pose(rng)
    y = express_in_frame(x, frame, layout)
    inv = np.linalg.inv(frame)
    got_l, got_r = action_to_poses(layout, y)
    np.testing.assert_allclose(got_l, inv @ left, atol=1e-9)
    np.testing.assert_allclose(got_r, inv @ right, atol=1e-9)
    np.testing.assert_allclose(y[:, 20:23], point @ inv[:3, :3].T + inv[:3, 3], atol=1e-9)
    np.testing.assert_array_equal(y[:, 18:20], grip)
    np.testing.assert_allclose(express_in_frame(y, inv, layout), x, atol=1e-9)


def test_images_follow_the_observation_rows(tmp_path: Path) -> None:
    store, _ = _world_store(tmp_path / "s.zarr", (6, 7), cameras=("head",))
    for cache in (False, True):
        sampler = SequenceSampler(store, n_obs_steps=2, horizon=4, cache_images=cache)
        batch = sampler.batch(np.array([5, 0, 5, 3]))
        t = batch["joint_pos"][..., 0]
        want = (t % 1000 + 10 * (t // 1000)).astype(np.uint8)
        assert batch["images/head"].shape == (4, 2, 4, 4, 3)
        np.testing.assert_array_equal(batch["images/head"][..., 0, 0, 0], want)


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    store, _ = _world_store(tmp_path / "s.zarr", (6,))
    with pytest.raises(ValueError, match="pad_after"):
        SequenceSampler(store, horizon=4, pad_after=4)
    with pytest.raises(ValueError, match="images/head"):
        SequenceSampler(store, keys=("ee_left", "images/head"))
    with pytest.raises(IndexError):
        SequenceSampler(store, horizon=4).batch([100])
    with pytest.raises(ValueError, match="channels"):
        express_in_frame(np.zeros((2, 19)), np.eye(4), store.layout)


def test_object_poses_come_with_the_observation_window(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    layout = ActionLayout.bimanual()
    store = EpisodeStore.create(tmp_path / "s.zarr", layout, cameras=(), objects=("tray",))
    length = 6
    tray = np.stack([_pose(rng) for _ in range(length)])
    step = np.arange(length, dtype=np.float64)
    store.add_episode({
        "action": poses_to_action(layout, [tray, tray], np.stack([step, step], -1)),
        "ee_left": tray, "ee_right": tray, "gripper": np.stack([step, step], -1),
        "base_pose": tray, "joint_pos": step[:, None], "objects/tray": tray,
    })
    sampler = SequenceSampler(store, n_obs_steps=2, horizon=4, pad_after=1)
    assert "objects/tray" in sampler.keys
    batch = sampler.batch(np.arange(len(sampler)))
    rows = batch["joint_pos"][..., 0].astype(int)  # (N, T_obs) time index of every window step
    assert batch["objects/tray"].shape == (len(sampler), 2, 4, 4)
    np.testing.assert_array_equal(batch["objects/tray"], tray.astype(np.float32)[rows])
    with pytest.raises(ValueError, match="objects/cup"):
        SequenceSampler(store, keys=("ee_left", "objects/cup"))
