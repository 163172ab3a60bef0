"""EpisodeStore: round trip, episode bookkeeping, refusals that leave the store unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from mof_core.action_space import ActionLayout
from mof_core.data.store import SCHEMA_VERSION, EpisodeStore


def _random_poses(rng: np.random.Generator, t: int) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(t, 3, 3)))
    q *= np.sign(np.linalg.det(q))[:, None, None]  # det +1
    poses = np.tile(np.eye(4), (t, 1, 1))
    poses[:, :3, :3] = q
    poses[:, :3, 3] = rng.normal(size=(t, 3))
    return poses


def _episode(rng: np.random.Generator, t: int, cameras=("head",), dim: int = 20, hw=(8, 6)) -> dict[str, np.ndarray]:
    ep = {
        "action": rng.normal(size=(t, dim)),
        "ee_left": _random_poses(rng, t),
        "ee_right": _random_poses(rng, t),
        "gripper": rng.uniform(size=(t, 2)),
        "base_pose": _random_poses(rng, t),
        "joint_pos": rng.normal(size=(t, 7)),
    }
    for cam in cameras:
        ep[f"images/{cam}"] = rng.integers(0, 256, size=(t, *hw, 3), dtype=np.uint8)
    return ep


def test_round_trip_with_images(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    store = EpisodeStore.create(tmp_path / "s.zarr", ActionLayout.bimanual(), cameras=("head", "left_wrist"),
                                image_size=(8, 6), action_dt=0.2, task="serving")
    eps = [_episode(rng, t, cameras=("head", "left_wrist")) for t in (5, 3, 7)]
    for i, ep in enumerate(eps):
        assert store.add_episode(ep, seed=10 + i, success=(i != 1)) == i
    reopened = EpisodeStore.open(tmp_path / "s.zarr")
    assert reopened.n_episodes == 3 and reopened.n_steps == 15
    np.testing.assert_array_equal(reopened.episode_ends, [5, 8, 15])
    assert reopened.episode_slice(1) == slice(5, 8)
    assert reopened.episode_seeds == [10, 11, 12]
    assert reopened.episode_success == [True, False, True]
    assert reopened.layout == ActionLayout.bimanual()
    assert reopened.attrs["task"] == "serving" and reopened.attrs["schema_version"] == SCHEMA_VERSION
    for i, ep in enumerate(eps):
        got = reopened.episode(i)
        for key, value in ep.items():
            if key.startswith("images/"):
                np.testing.assert_array_equal(got[key], value)
            else:
                np.testing.assert_allclose(got[key], value.astype(np.float32), rtol=0, atol=0)
    assert reopened.array("images/head").chunks[0] == 1  # one image per chunk
    assert reopened.array("action").shape == (15, 20)


def test_lowdim_store_has_no_image_keys_and_appends(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    store = EpisodeStore.create(tmp_path / "s.zarr", ActionLayout.bimanual(), cameras=())
    store.add_episode(_episode(rng, 4, cameras=()), seed=0)
    assert "images/head" not in store.keys
    appended = EpisodeStore.open(tmp_path / "s.zarr", mode="a")
    appended.add_episode(_episode(rng, 6, cameras=()), seed=1)
    assert EpisodeStore.open(tmp_path / "s.zarr").n_steps == 10


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda ep: ep.pop("gripper"), "missing keys"),
        (lambda ep: ep.update(extra=np.zeros((5, 1))), "unknown keys"),
        (lambda ep: ep.update(action=np.zeros((5, 19))), "'action'"),
        (lambda ep: ep.update(joint_pos=np.zeros((4, 7))), "'joint_pos' has 4 time steps"),
        (lambda ep: ep["ee_left"].__setitem__((2, 0, 0), 3.0), "'ee_left'"),
        (lambda ep: ep["base_pose"].__setitem__((0, 3, 3), 2.0), "'base_pose'"),
        (lambda ep: ep["action"].__setitem__((1, 1), np.nan), "NaN"),
        (lambda ep: ep.update({"images/head": np.zeros((5, 8, 6, 3), np.float32)}), "uint8"),
        (lambda ep: ep.update({"images/head": np.zeros((5, 8, 8, 3), np.uint8)}), "'images/head' has shape"),
    ],
)
def test_bad_episode_is_refused_and_store_unchanged(tmp_path: Path, mutate, message: str) -> None:
    rng = np.random.default_rng(2)
    store = EpisodeStore.create(tmp_path / "s.zarr", ActionLayout.bimanual(), cameras=("head",), image_size=(8, 6))
    store.add_episode(_episode(rng, 5), seed=0)
    before = {k: np.asarray(store.array(k)[:]).copy() for k in store.keys}
    bad = _episode(rng, 5)
    mutate(bad)
    with pytest.raises(ValueError, match=message):
        store.add_episode(bad, seed=1)
    assert store.n_episodes == 1 and store.episode_seeds == [0]
    for k, v in before.items():
        np.testing.assert_array_equal(store.array(k)[:], v)


def test_reflection_is_not_a_pose(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    store = EpisodeStore.create(tmp_path / "s.zarr", ActionLayout.bimanual(), cameras=())
    ep = _episode(rng, 3, cameras=())
    ep["ee_right"][1, :3, 0] *= -1.0
    with pytest.raises(ValueError, match="determinant"):
        store.add_episode(ep)


def test_open_refuses_unknown_schema_and_layout(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    path = tmp_path / "s.zarr"
    EpisodeStore.create(path, ActionLayout.bimanual(), cameras=()).add_episode(_episode(rng, 3, cameras=()))
    group = zarr.open_group(str(path), mode="r+")
    group.attrs["schema_version"] = 99
    with pytest.raises(ValueError, match="schema version 99"):
        EpisodeStore.open(path)
    group.attrs["schema_version"] = SCHEMA_VERSION
    layout = dict(group.attrs["layout"])
    layout["channel_names"] = [*layout["channel_names"][:-1], "left.bogus"]
    group.attrs["layout"] = layout
    with pytest.raises(ValueError, match=r"left\.bogus"):
        EpisodeStore.open(path)


def test_create_refuses_existing_path_and_read_only_writes(tmp_path: Path) -> None:
    path = tmp_path / "s.zarr"
    EpisodeStore.create(path, ActionLayout.bimanual(), cameras=())
    with pytest.raises(FileExistsError):
        EpisodeStore.create(path, ActionLayout.bimanual(), cameras=())
    with pytest.raises(PermissionError):
        EpisodeStore.open(path).add_episode(_episode(np.random.default_rng(5), 2, cameras=()))
    with pytest.raises(FileNotFoundError):
        EpisodeStore.open(tmp_path / "missing.zarr")
    assert json.loads(json.dumps(EpisodeStore.open(path).attrs))["cameras"] == []


def test_object_poses_round_trip_in_their_own_keys(tmp_path: Path) -> None:
    rng = np.random.default_rng(6)
    store = EpisodeStore.create(tmp_path / "s.zarr", ActionLayout.bimanual(), cameras=(), objects=("cup", "plate"))
    assert store.keys[-2:] == ("objects/cup", "objects/plate") and store.objects == ("cup", "plate")
    ep = _episode(rng, 4, cameras=())
    ep["objects/cup"], ep["objects/plate"] = _random_poses(rng, 4), _random_poses(rng, 4)
    store.add_episode(ep)
    got = EpisodeStore.open(tmp_path / "s.zarr").episode(0)
    np.testing.assert_array_equal(got["objects/plate"], ep["objects/plate"].astype(np.float32))
    assert got["objects/cup"].dtype == np.float32 and got["objects/cup"].shape == (4, 4, 4)
    missing = dict(ep)
    missing.pop("objects/plate")
    with pytest.raises(ValueError, match=r"missing keys \['objects/plate'\]"):
        store.add_episode(missing)
    sheared = dict(ep)
    sheared["objects/cup"] = ep["objects/cup"].copy()
    sheared["objects/cup"][0, 0, 0] *= 1.5
    with pytest.raises(ValueError, match="'objects/cup'"):
        store.add_episode(sheared)
    assert store.n_episodes == 1
    with pytest.raises(ValueError, match="distinct"):
        EpisodeStore.create(tmp_path / "t.zarr", ActionLayout.bimanual(), cameras=(), objects=("cup", "cup"))


def test_store_of_schema_version_1_is_refused_with_what_to_do(tmp_path: Path) -> None:
    path = tmp_path / "old.zarr"
    EpisodeStore.create(path, ActionLayout.bimanual(), cameras=())
    group = zarr.open_group(str(path), mode="r+")
    group.attrs["schema_version"] = 1  # what a store written before object poses looks like
    del group.attrs["objects"]
    with pytest.raises(ValueError, match=r"schema version 1, this code reads version 2 .*objects.*mof demos"):
        EpisodeStore.open(path)
