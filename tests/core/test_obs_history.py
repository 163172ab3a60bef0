"""mof_core.obs_history: alignment by timestamps, padding at start, staleness and bad samples."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mof_core.obs_history import ObservationError, ObservationHistory, ObservationHistoryConfig

S = 1_000_000_000
MS = 1_000_000


def _fill(hist: ObservationHistory, stream: str, t0: float, t1: float, rate: float) -> None:
    """Samples whose value is their own time (s), so a test can read which one was picked."""
    for t in np.arange(t0, t1 + 1e-9, 1.0 / rate):
        hist.add(stream, round(t * S), np.array([t]))


def test_window_picks_the_samples_nearest_each_step() -> None:
    hist = ObservationHistory(["joints", "camera"], ObservationHistoryConfig(n_obs_steps=2, dt_obs=0.2))
    _fill(hist, "joints", 0.0, 2.0, 100.0)
    _fill(hist, "camera", 0.0, 1.95, 10.0)  # newest camera frame at 1.9 s
    w = hist.window(now_ns=2 * S)
    # t_ref is the newest time every stream has reached: the camera's 1.9 s
    assert w.stamp_ns == round(1.9 * S)
    assert w.step_times_ns == (round(1.7 * S), round(1.9 * S))
    np.testing.assert_allclose(w.streams["joints"][:, 0], [1.7, 1.9], atol=1e-9)
    np.testing.assert_allclose(w.streams["camera"][:, 0], [1.7, 1.9], atol=1e-9)
    assert w.streams["joints"].shape == (2, 1)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 4),
    st.floats(0.05, 0.5),
    st.floats(5.0, 200.0),
    st.floats(1.0, 5.0),
)
def test_every_picked_sample_is_the_nearest_within_tolerance(n_obs: int, dt: float, rate: float, t_end: float) -> None:
    cfg = ObservationHistoryConfig(n_obs_steps=n_obs, dt_obs=dt, tolerance=max(0.5 / rate, 1e-3) + 1e-6,
                                   buffer_duration=n_obs * dt + 1.0, max_age=10.0)
    hist = ObservationHistory(["s"], cfg)
    _fill(hist, "s", 0.0, t_end, rate)
    w = hist.window(now_ns=round(t_end * S))
    for t_k, used in zip(w.step_times_ns, w.sample_stamps_ns["s"]):
        # padding may hold at the start; otherwise the error is at most half a sample period
        if t_k >= 0:
            assert abs(used - t_k) <= 0.5 * S / rate + MS
    assert np.all(np.diff(w.streams["s"][:, 0]) >= 0)


def test_start_of_episode_pads_with_the_first_sample() -> None:
    hist = ObservationHistory(["joints"], ObservationHistoryConfig(n_obs_steps=2, dt_obs=0.2))
    hist.add("joints", 10 * S, np.array([1.0]))
    w = hist.window(now_ns=10 * S)
    np.testing.assert_array_equal(w.streams["joints"][:, 0], [1.0, 1.0])


def test_missing_stream_is_named() -> None:
    hist = ObservationHistory(["joints", "odom"])
    hist.add("joints", S, np.zeros(3))
    with pytest.raises(ObservationError, match="'odom'"):
        hist.window(now_ns=S)


def test_stale_observations_are_refused_naming_the_stream() -> None:
    hist = ObservationHistory(["joints", "odom"], ObservationHistoryConfig(max_age=0.5))
    _fill(hist, "joints", 0.0, 3.0, 100.0)
    _fill(hist, "odom", 0.0, 2.0, 100.0)  # odometry stopped at 2 s
    with pytest.raises(ObservationError, match=r"'odom' is 1\.000 s old"):
        hist.window(now_ns=3 * S)
    assert hist.window(now_ns=round(2.4 * S)).stamp_ns == 2 * S


def test_a_gap_in_a_stream_is_refused() -> None:
    hist = ObservationHistory(["camera"], ObservationHistoryConfig(n_obs_steps=2, dt_obs=0.2, tolerance=0.05))
    hist.add("camera", S, np.zeros(1))
    hist.add("camera", round(1.6 * S), np.zeros(1))  # nothing near 1.4 s
    with pytest.raises(ObservationError, match=r"no sample within 0\.050 s"):
        hist.window(now_ns=round(1.6 * S))


def test_bad_samples_are_refused_and_change_nothing() -> None:
    hist = ObservationHistory(["joints"])
    hist.add("joints", S, np.zeros(3))
    with pytest.raises(ObservationError, match="non-finite"):
        hist.add("joints", 2 * S, np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ObservationError, match="shape"):
        hist.add("joints", 2 * S, np.zeros(4))
    with pytest.raises(ObservationError, match="unknown stream"):
        hist.add("wheels", 2 * S, np.zeros(4))
    assert hist.newest_stamp_ns("joints") == S


def test_out_of_order_samples_are_sorted() -> None:
    hist = ObservationHistory(["s"], ObservationHistoryConfig(n_obs_steps=3, dt_obs=0.5, tolerance=0.1, max_age=2.0))
    for t in (3.0, 2.0, 2.5, 2.9):
        hist.add("s", round(t * S), np.array([t]))
    w = hist.window(now_ns=3 * S)
    np.testing.assert_allclose(w.streams["s"][:, 0], [2.0, 2.5, 3.0])
    hist.add("s", round(2.5 * S), np.array([-1.0]))  # same stamp again: replaces the sample
    np.testing.assert_allclose(hist.window(now_ns=3 * S).streams["s"][:, 0], [2.0, -1.0, 3.0])


def test_a_clock_jump_back_clears_the_stream_and_never_mixes_episodes() -> None:
    hist = ObservationHistory(["s", "t"], ObservationHistoryConfig(max_age=0.5))
    _fill(hist, "s", 2.0, 3.0, 10.0)
    _fill(hist, "t", 2.0, 3.0, 10.0)
    hist.add("s", round(2.1 * S), np.array([2.1]))  # sim reset: time restarts 0.9 s earlier
    assert hist.newest_stamp_ns("s") == round(2.1 * S)
    np.testing.assert_allclose(hist.window(now_ns=round(2.1 * S), streams=["s"]).streams["s"][:, 0], [2.1, 2.1])
    # stream t has not seen the new episode yet: its samples are ahead of the clock, refused
    with pytest.raises(ObservationError, match="clock jumped back"):
        hist.window(now_ns=round(2.1 * S), streams=["t"])


def test_clear_forgets_everything() -> None:
    hist = ObservationHistory(["s"])
    hist.add("s", S, np.zeros(2))
    hist.clear()
    assert hist.newest_stamp_ns("s") is None
    hist.add("s", S, np.zeros(5))  # the shape may change after a clear


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_obs_steps": 0}, "n_obs_steps"),
        ({"dt_obs": 0.0}, "dt_obs"),
        ({"max_age": -1.0}, "max_age"),
        ({"tolerance": 0.0}, "tolerance"),
        ({"n_obs_steps": 20, "buffer_duration": 1.0}, "buffer_duration"),
    ],
)
def test_config_validation(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ObservationHistoryConfig(**kwargs)
