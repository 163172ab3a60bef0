"""`ActionChunkData`, the one chunk representation: what it stores exactly, and every invalid chunk
refused at construction with a ValueError naming the problem (decoding's own refusals, of valid
chunks this controller cannot execute, are in test_scheduler.py)."""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from mof_core.action_space import ActionLayout
from mof_core.control.chunk import ActionChunkData, decode_chunk, ns_to_seconds
from mof_core.control.config import SchedulerConfig

NAMES = ("a", "b", "c")


def chunk(**changes: object) -> ActionChunkData:
    fields: dict[str, object] = dict(stamp_ns=1_500_000_000, dt=0.2, actions=np.arange(12.0).reshape(4, 3),
                                     channel_names=NAMES, frame_id="base")
    fields.update(changes)
    return ActionChunkData(**fields)  # type: ignore[arg-type]


def test_fields_and_derived_sizes() -> None:
    c = chunk()
    assert (c.horizon, c.action_dim) == (4, 3) and c.channel_names == NAMES and c.frame_id == "base"
    assert c.actions.dtype == np.float64 and c.actions[1, 2] == 5.0
    assert isinstance(c.stamp_ns, int) and c.stamp_ns == 1_500_000_000 and c.stamp == 1.5
    np.testing.assert_array_equal(c.due_times_ns(), 1_500_000_000 + np.array([0, 200_000_000, 400_000_000, 600_000_000]))
    assert ActionChunkData(np.int64(7), np.float32(0.5), [[1.0]], ["x"]).stamp_ns == 7  # numpy scalars and lists


@given(st.integers(0, 2**62))
@example(9_999_999_999_999_999)  # past 2⁵³: float(ns) / 1e9 gives 1e7, the correct rounding 9999999.999999998
def test_the_stamp_is_exact_in_ns_and_the_seconds_use_the_sensor_conversion(ns: int) -> None:
    c = chunk(stamp_ns=ns)
    assert c.stamp_ns == ns  # an int: no float rounding, however late the clock
    assert c.stamp == ns_to_seconds(ns)  # the float controller_node gives a sensor sample at ns
    # correctly rounded: the nearest double to ns / 10⁹ (exact rationals). float(ns) / 1e9 is that
    # only up to 2⁵³ ns (~104 days), where float(ns) is still exact; a wall-clock stamp (~1.8e18 ns)
    # is past it, which is why the conversion divides the integer
    assert abs(Fraction(c.stamp) - Fraction(ns, 10**9)) <= Fraction(math.ulp(c.stamp)) / 2
    if ns <= 2**53:
        assert c.stamp == ns / 1e9


@given(st.integers(0, 10**12))
def test_seconds_with_nine_decimals_survive_the_round_trip(ns: int) -> None:
    """A caller in s (the sim, the tests: t = 0.3) gets its t back: ns · 1e-9 would give
    0.30000000000000004 for 0.3, a chunk "ahead" of the clock sample it was stamped at."""
    t = ns / 1e9  # the double nearest to the 9-decimal time
    assert chunk(stamp_ns=round(t * 1e9)).stamp == t


def test_a_chunk_cannot_change_after_it_was_checked() -> None:
    source = np.zeros((2, 3))
    c = chunk(actions=source)
    source[0, 0] = np.nan  # the caller's array is not the chunk's
    assert c.actions[0, 0] == 0.0
    with pytest.raises(ValueError, match="read-only"):
        c.actions[0, 0] = np.nan
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.dt = -1.0  # type: ignore[misc]


def test_equality_is_every_field_with_the_actions_bitwise() -> None:
    assert chunk() == chunk() and chunk() == chunk(actions=np.arange(12, dtype=np.float32).reshape(4, 3))
    assert chunk() != chunk(stamp_ns=1_500_000_001)
    assert chunk() != chunk(dt=0.25)
    assert chunk() != chunk(frame_id="other")
    assert chunk() != chunk(channel_names=("a", "c", "b"))
    assert chunk() != chunk(actions=np.arange(12.0).reshape(4, 3) + np.eye(4, 3) * 1e-12)
    assert chunk() != chunk(actions=np.arange(12.0).reshape(3, 4), channel_names=("a", "b", "c", "d"))
    with pytest.raises(TypeError):
        hash(chunk())


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"stamp_ns": 1.5}, "stamp_ns must be an integer"),
        ({"stamp_ns": True}, "stamp_ns must be an integer"),
        ({"dt": 0.0}, "dt must be a positive finite"),
        ({"dt": -0.2}, "dt must be a positive finite"),
        ({"dt": float("nan")}, "dt must be a positive finite"),
        ({"dt": float("inf")}, "dt must be a positive finite"),
        ({"dt": "0.2"}, "dt must be a positive finite"),
        ({"actions": np.zeros(12)}, r"must be \(horizon >= 1, action_dim >= 1\), got shape \(12,\)"),
        ({"actions": np.zeros((0, 3))}, r"got shape \(0, 3\)"),
        ({"actions": np.zeros((4, 3, 1))}, "got shape"),
        ({"actions": [["x", "y", "z"]]}, "actions must be numbers"),
        ({"actions": np.where(np.arange(3) == 1, np.nan, np.zeros((4, 3)))}, "non-finite actions .first at step 0, channel b"),
        ({"actions": np.where(np.arange(4)[:, None] == 2, np.inf, np.zeros((4, 3)))}, "non-finite actions .first at step 2, channel a"),
        ({"channel_names": ("a", "b")}, "channel_names has 2 names but actions has 3 channels"),
        ({"channel_names": ("a", "b", "c", "d")}, "channel_names has 4 names"),
        ({"channel_names": ("a", "b", "a")}, r"duplicates: \['a'\]"),
        ({"channel_names": ("a", "", "c")}, "non-empty strings"),
        ({"channel_names": "abc"}, "non-empty strings"),  # not three names "a", "b", "c"
        ({"frame_id": ""}, r"frame_id \(an ActionChunk's header\.frame_id\) must name"),
        ({"frame_id": None}, "frame_id"),
    ],
)
def test_invalid_chunks_are_refused_naming_the_problem(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        chunk(**changes)


def test_replace_checks_again() -> None:
    with pytest.raises(ValueError, match="non-finite"):
        dataclasses.replace(chunk(), actions=np.full((4, 3), np.nan))


def test_from_flat_is_row_major_and_refuses_inconsistent_sizes() -> None:
    c = ActionChunkData.from_flat(5, 0.2, 2, 3, NAMES, [0, 1, 2, 3, 4, 5], "base")
    np.testing.assert_array_equal(c.actions, [[0, 1, 2], [3, 4, 5]])
    assert c == ActionChunkData(5, 0.2, np.arange(6.0).reshape(2, 3), NAMES)
    with pytest.raises(ValueError, match=r"has 6 values, expected horizon\*action_dim = 3\*3 = 9"):
        ActionChunkData.from_flat(5, 0.2, 3, 3, NAMES, range(6), "base")
    with pytest.raises(ValueError, match="action_dim 2 does not match its 3 channel_names"):
        ActionChunkData.from_flat(5, 0.2, 3, 2, NAMES, range(6), "base")
    with pytest.raises(ValueError, match="horizon and action_dim must be integers >= 1"):
        ActionChunkData.from_flat(5, 0.2, 0, 3, NAMES, [], "base")
    with pytest.raises(ValueError, match="horizon and action_dim must be integers >= 1"):
        ActionChunkData.from_flat(5, 0.2, -2, -3, NAMES, range(6), "base")
    with pytest.raises(ValueError, match="non-finite"):
        ActionChunkData.from_flat(5, 0.2, 2, 3, NAMES, [0, 1, 2, 3, float("nan"), 5], "base")


def test_decoding_keeps_the_stamp_and_due_times() -> None:
    layout = ActionLayout.bimanual()
    actions = np.zeros((3, layout.dim))
    for side in ("left", "right"):
        arm = layout.arm(side)
        actions[:, arm.rot_col1] = [1.0, 0.0, 0.0]
        actions[:, arm.rot_col2] = [0.0, 1.0, 0.0]
    c = ActionChunkData(12_345_678_901, 0.25, actions, layout.channel_names)
    decoded = decode_chunk(c, SchedulerConfig())
    assert decoded.stamp == c.stamp
    np.testing.assert_allclose(decoded.times, c.due_times_ns() / 1e9, rtol=0, atol=1e-12)
