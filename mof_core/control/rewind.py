"""Messages from before a clock rewind, told apart from messages stamped in the future.

A simulator reset rewinds the clock (sim time) from ``before`` to ``after``. Messages sent
before the reset (a wrench, a joint state, odometry, a chunk planned on the old clock) can still
be on their way, and reach a node after it has seen the clock go back: stamped on the old clock,
they then look up to ``before - after`` seconds in the future. Judged by the rule for future
stamps they would be refused loudly (and hold the robot), though nothing is wrong.

`RewindLeftovers` decides, per message, whether it is such a leftover:

    leftover(source, stamp, now) ⇔ a rewind before → after was seen
                                   ∧ now − after ≤ window_s          (right after the jump)
                                   ∧ source has sent nothing on the new clock since
                                   ∧ now + tolerance_s < stamp ≤ before + tolerance_s

A message stamped at most ``tolerance_s`` ahead of ``now`` is on the new clock: its source has
caught up, and since one sender's messages arrive in order, nothing older of that source can
follow. So a stamp ahead of the clock is a leftover only while it can be one: right after the
jump, before its source caught up, and no later than the old clock itself (plus the tolerance,
what the old clock would have accepted). Anything else stamped in the future is refused as
before: a sender whose clock runs ahead outside a reset, or further ahead than the old clock.
A leftover is dropped, counted in ``dropped`` (by source), and used for nothing.
"""

from __future__ import annotations

import math

#: Clock time (s) after a rewind is noticed during which a message can still be a leftover of the
#: time before it. Leftovers are what was in flight at the jump: delivered within a few executor
#: passes of the first reading on the new clock, while a source's first message on the new clock
#: ends its own window at once. The bound keeps a stream whose clock is genuinely ahead from
#: being dropped quietly for long after a reset: it is then refused (and logged) as any other.
LEFTOVER_WINDOW_S = 0.5


class RewindLeftovers:
    """See the module doc. ``tolerance_s``: how far ahead of the clock a stamp may be (the
    controller's ``scheduler.future_tolerance_s``); ``window_s``: `LEFTOVER_WINDOW_S`."""

    def __init__(self, tolerance_s: float, window_s: float = LEFTOVER_WINDOW_S) -> None:
        if not (math.isfinite(tolerance_s) and tolerance_s >= 0.0):
            raise ValueError(f"tolerance_s must be finite and >= 0, got {tolerance_s!r}")
        if not (math.isfinite(window_s) and window_s >= 0.0):
            raise ValueError(f"window_s must be finite and >= 0, got {window_s!r}")
        self.tolerance_s = float(tolerance_s)
        self.window_s = float(window_s)
        #: The clock before the newest rewind, and the clock at which it was noticed (-inf: none).
        self.before = -math.inf
        self.after = -math.inf
        self._caught_up: set[str] = set()
        #: Leftovers dropped, by source.
        self.dropped: dict[str, int] = {}

    def rewound(self, before: float, after: float) -> None:
        """The clock went back from ``before`` to ``after`` (``after < before``)."""
        if not after < before:
            raise ValueError(f"a rewind goes back: {after!r} is not before {before!r}")
        self.before = float(before)
        self.after = float(after)
        self._caught_up.clear()

    def is_leftover(self, source: str, stamp: float, now: float) -> bool:
        """Whether the message of ``source`` stamped ``stamp``, received at ``now``, is a leftover
        of the time before the newest rewind (module doc); counted in ``dropped`` when it is."""
        if self.after == -math.inf or not math.isfinite(stamp):
            return False  # no rewind seen; a non-finite stamp is the input checks' to refuse
        if stamp <= now + self.tolerance_s:
            self._caught_up.add(source)  # on the new clock: nothing older of it can follow
            return False
        if now - self.after > self.window_s or source in self._caught_up or stamp > self.before + self.tolerance_s:
            return False
        self.dropped[source] = self.dropped.get(source, 0) + 1
        return True

    @property
    def total(self) -> int:
        """Leftovers dropped, all sources."""
        return sum(self.dropped.values())
