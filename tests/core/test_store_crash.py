"""EpisodeStore crash safety: an episode is committed by its `episode_ends` entry, written last.

A process that dies while appending leaves rows (and maybe bookkeeping attributes) past the last
committed episode. Reopening must show only committed episodes, drop the rest with a warning, and
the next append must read back exactly what was written.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
import zarr

from mof_core.action_space import ActionLayout
from mof_core.data.store import EpisodeStore
from tests.core.test_store import _episode


def _store_with_two_episodes(tmp_path: Path, rng: np.random.Generator) -> tuple[Path, list[dict[str, np.ndarray]]]:
    path = tmp_path / "s.zarr"
    store = EpisodeStore.create(path, ActionLayout.bimanual(), cameras=("head",), image_size=(8, 6))
    eps = [_episode(rng, t) for t in (5, 4)]
    for i, ep in enumerate(eps):
        store.add_episode(ep, seed=i)
    return path, eps


def _crash_after_data(path: Path, episode: dict[str, np.ndarray], attrs_too: bool, torn_ends: bool) -> None:
    """What `add_episode` leaves when the process dies after the data rows (and optionally later steps)."""
    group = zarr.open_group(str(path), mode="r+")
    for key, value in episode.items():
        dtype = np.uint8 if key.startswith("images/") else np.float32
        cast(zarr.Array, group[f"data/{key}"]).append(value.astype(dtype), axis=0)
    if attrs_too:
        attrs: dict[str, Any] = dict(group.attrs)
        group.attrs.update({"episode_seeds": [*attrs["episode_seeds"], 99],
                            "episode_success": [*attrs["episode_success"], True]})
    if torn_ends:  # the ends array resized (its metadata written) but its chunk not yet: fill value 0
        ends = cast(zarr.Array, group["meta/episode_ends"])
        ends.resize((ends.shape[0] + 1,))


def _assert_exact(store: EpisodeStore, eps: list[dict[str, np.ndarray]]) -> None:
    assert store.n_episodes == len(eps)
    np.testing.assert_array_equal(store.episode_ends, np.cumsum([len(ep["action"]) for ep in eps]))
    for i, ep in enumerate(eps):
        got = store.episode(i)
        for key, value in ep.items():
            np.testing.assert_array_equal(got[key], value.astype(got[key].dtype), err_msg=f"episode {i} {key}")


@pytest.mark.parametrize(("attrs_too", "torn_ends"), [(False, False), (True, False), (True, True)])
def test_crash_between_data_and_episode_ends_drops_the_uncommitted_rows(tmp_path: Path, attrs_too: bool,
                                                                         torn_ends: bool) -> None:
    rng = np.random.default_rng(3)
    path, eps = _store_with_two_episodes(tmp_path, rng)
    _crash_after_data(path, _episode(rng, 6), attrs_too, torn_ends)

    with pytest.warns(UserWarning, match=r"6 uncommitted rows"):
        readonly = EpisodeStore.open(path)  # a reader sees the committed episodes only
    _assert_exact(readonly, eps)
    assert readonly.n_steps == 9 and readonly.episode_seeds == [0, 1]

    with pytest.warns(UserWarning, match=r"dropping 6 uncommitted rows"):
        store = EpisodeStore.open(path, mode="a")
    new = _episode(rng, 3)
    assert store.add_episode(new, seed=7) == 2
    reopened = EpisodeStore.open(path)  # no warning now: the store is consistent again
    _assert_exact(reopened, [*eps, new])
    assert reopened.episode_seeds == [0, 1, 7] and reopened.array("action").shape[0] == 12


def test_missing_committed_rows_are_refused(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    path, _ = _store_with_two_episodes(tmp_path, rng)
    group = zarr.open_group(str(path), mode="r+")
    cast(zarr.Array, group["data/gripper"]).resize((7, 2))  # rows 7, 8 of a committed episode gone
    with pytest.raises(ValueError, match=r"data/gripper has 7 rows.*episode_ends.*9"):
        EpisodeStore.open(path)


def test_clean_store_opens_without_warning(tmp_path: Path) -> None:
    import warnings

    path, eps = _store_with_two_episodes(tmp_path, np.random.default_rng(5))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _assert_exact(EpisodeStore.open(path, mode="a"), eps)
