"""mof_core.analysis.router_plot: progress resampling, the across-episode mean, the PNG."""

from __future__ import annotations

import numpy as np
import pytest

from mof_core.analysis.router_plot import RouterEpisode, plot_router_weights, router_trajectories

NAMES = ("base_rel", "left", "right", "rel_traj")
S = 1_000_000_000


def _episode(t0: float, t1: float, n: int, start: np.ndarray, end: np.ndarray) -> RouterEpisode:
    stamps = np.linspace(t0, t1, n)
    alpha = np.linspace(0, 1, n)[:, None]
    return RouterEpisode((stamps * S).astype(np.int64), (1 - alpha) * start + alpha * end)


def test_progress_is_normalised_per_episode_and_resampling_is_linear() -> None:
    a = np.array([0.7, 0.1, 0.1, 0.1])
    b = np.array([0.1, 0.1, 0.1, 0.7])
    # two episodes of different length and start time, same handoff over progress
    eps = [_episode(3.0, 10.0, 8, a, b), _episode(100.0, 130.0, 25, a, b)]
    traj = router_trajectories(eps, NAMES, grid_points=11)
    np.testing.assert_allclose(traj.grid, np.linspace(0, 1, 11))
    expected = (1 - traj.grid)[:, None] * a + traj.grid[:, None] * b
    for ep in traj.per_episode:
        np.testing.assert_allclose(ep, expected, atol=1e-12)
    np.testing.assert_allclose(traj.mean.sum(axis=1), 1.0)


def test_mean_is_the_average_over_episodes() -> None:
    u = np.full(4, 0.25)
    one = np.array([1.0, 0.0, 0.0, 0.0])
    eps = [_episode(0, 1, 2, u, u), _episode(0, 1, 2, one, one)]
    traj = router_trajectories(eps, NAMES)
    np.testing.assert_allclose(traj.mean, np.tile((u + one) / 2, (101, 1)))


def test_single_chunk_episode_is_constant_and_unsorted_stamps_are_sorted() -> None:
    w = np.array([[0.4, 0.3, 0.2, 0.1]])
    traj = router_trajectories([RouterEpisode(np.array([5]), w)], NAMES, grid_points=5)
    np.testing.assert_allclose(traj.per_episode[0], np.tile(w, (5, 1)))
    ep = RouterEpisode(np.array([2 * S, S]), np.array([[0.0, 1.0, 0, 0], [1.0, 0.0, 0, 0]]))
    np.testing.assert_allclose(ep.weights[0], [1.0, 0.0, 0, 0])
    np.testing.assert_allclose(ep.progress(), [0.0, 1.0])


def test_bad_inputs_are_named() -> None:
    with pytest.raises(ValueError, match="sum to 1"):
        RouterEpisode(np.array([0]), np.array([[0.5, 0.6]]))
    with pytest.raises(ValueError, match="weights must be"):
        RouterEpisode(np.array([0, 1]), np.array([[0.5, 0.5]]))
    with pytest.raises(ValueError, match="no episodes"):
        router_trajectories([], NAMES)
    with pytest.raises(ValueError, match="2 experts, expected 4"):
        router_trajectories([RouterEpisode(np.array([0]), np.array([[0.5, 0.5]]))], NAMES)


def test_png_is_written_with_the_expert_colours(tmp_path) -> None:
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt

    a = np.array([0.85, 0.05, 0.05, 0.05])
    traj = router_trajectories([_episode(0, 4, 5, a, a)], NAMES)
    path = plot_router_weights(traj, tmp_path / "router.png", title="test")
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)[:, :, :3]
    first = np.array(plt.matplotlib.colors.to_rgb(plt.rcParams["axes.prop_cycle"].by_key()["color"][0]))
    # the bold line of the dominant expert is drawn: many pixels in its colour
    assert int(np.sum(np.all(np.abs(img - first) < 0.02, axis=2))) > 200
