"""`RewindLeftovers`: after a clock rewind, what was sent on the old clock and arrives late is a
leftover (dropped quietly); what is stamped in the future otherwise is not (refused as ever)."""

from __future__ import annotations

import math

import pytest

from mof_core.control.rewind import LEFTOVER_WINDOW_S, RewindLeftovers

TOL = 0.5


def rewound(before: float = 7.52, after: float = 0.52) -> RewindLeftovers:
    leftovers = RewindLeftovers(TOL)
    leftovers.rewound(before, after)
    return leftovers


def test_without_a_rewind_nothing_is_a_leftover() -> None:
    leftovers = RewindLeftovers(TOL)
    assert not leftovers.is_leftover("right_wrench", 7.52, 0.52)  # 7 s in the future: refused, not dropped
    assert leftovers.total == 0


def test_old_clock_messages_right_after_the_jump_are_leftovers_until_their_source_catches_up() -> None:
    leftovers = rewound()
    # the CI run's "right wrench is stamped 7.000 s in the future" and "chunk stamped 7.010 s in the future"
    assert leftovers.is_leftover("right_wrench", 7.52, 0.52)
    assert leftovers.is_leftover("chunk", 7.53, 0.52)
    assert leftovers.is_leftover("right_wrench", 7.53, 0.52)  # the next one in flight too
    assert not leftovers.is_leftover("right_wrench", 0.53, 0.53)  # on the new clock: caught up
    # one sender's messages arrive in order: after its first on the new clock, a stamp that far
    # ahead is not explained by the rewind
    assert not leftovers.is_leftover("right_wrench", 7.54, 0.54)
    assert leftovers.is_leftover("left_wrench", 7.53, 0.54)  # another source has not caught up yet
    assert leftovers.dropped == {"right_wrench": 2, "chunk": 1, "left_wrench": 1} and leftovers.total == 4


def test_a_stamp_within_the_tolerance_is_not_a_leftover_but_a_message_on_the_new_clock() -> None:
    leftovers = rewound()
    assert not leftovers.is_leftover("odom", 0.52 + TOL, 0.52)
    assert not leftovers.is_leftover("odom", 7.0, 0.52)  # caught up: judged by the usual rules


def test_beyond_the_old_clock_or_after_the_window_a_future_stamp_is_not_a_leftover() -> None:
    leftovers = rewound()
    assert not leftovers.is_leftover("joint_states", 7.52 + TOL + 0.01, 0.52)  # later than the old clock allows
    assert leftovers.is_leftover("joint_states", 7.52 + TOL, 0.52)
    late = 0.52 + LEFTOVER_WINDOW_S + 0.01
    assert not leftovers.is_leftover("odom", 7.0, late)  # long after the reset: a clock genuinely ahead
    assert not leftovers.is_leftover("chunk", math.nan, 0.52)  # the input checks refuse that one
    assert leftovers.total == 1


def test_a_new_rewind_starts_afresh() -> None:
    leftovers = rewound()
    assert not leftovers.is_leftover("chunk", 0.55, 0.55)
    leftovers.rewound(3.0, 0.51)
    assert leftovers.is_leftover("chunk", 3.01, 0.51)  # caught up before, not since this rewind
    assert not leftovers.is_leftover("chunk", 7.53, 0.51)  # beyond this rewind's old clock


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="tolerance"):
        RewindLeftovers(-1.0)
    with pytest.raises(ValueError, match="window"):
        RewindLeftovers(TOL, math.inf)
    with pytest.raises(ValueError, match="goes back"):
        RewindLeftovers(TOL).rewound(0.5, 7.5)
