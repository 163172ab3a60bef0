"""Keep Python's cyclic garbage collector out of the control cycle.

CPython starts a collection whenever enough container objects were allocated since the last
one, in whatever code happens to allocate next. Measured on the 2-core dev machine: a cycle that
a generation-0 pass landed in took ~250 µs longer (median 605 against 348 µs), and a full pass
over what the controller process holds (1.7·10⁵ tracked objects: numpy, pinocchio, rclpy, and
torch through `mof_core.rotation`) took 157 ms of CPU (620 ms wall at load 13) — rare, but a
whole missed second of control when it comes. After ``gc.freeze()`` the same pass takes a few
microseconds. `OutOfLoopCollector` therefore

* `enter()`: collects once, then ``gc.freeze()`` moves every object alive at start-up into the
  permanent generation (never scanned again), and ``gc.disable()`` stops automatic collections;
* `after_cycle()`: called once the cycle's command is out (in the slack of the period), runs
  the collection CPython would have run by now, with its own thresholds (t₀ new objects →
  generation 0; every t₁-th of those → generation 1; every t₂-th of those → generation 2);
* `exit()`: re-enables automatic collection (the frozen objects stay frozen).

Reference counting still frees everything that is not in a cycle at once; only cycles wait for
the next `after_cycle`.
"""

from __future__ import annotations

import gc


class OutOfLoopCollector:
    """Garbage collection at a point of the caller's choosing (see module docstring)."""

    def __init__(self, thresholds: tuple[int, int, int] | None = None) -> None:
        self.thresholds = thresholds or gc.get_threshold()
        if len(self.thresholds) != 3 or min(self.thresholds) < 1:
            raise ValueError(f"thresholds must be three integers >= 1, got {self.thresholds!r}")
        #: Collections run by `after_cycle`, per generation.
        self.collections = [0, 0, 0]
        self.active = False
        self._was_enabled = True

    def enter(self) -> None:
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        self.active = True

    def after_cycle(self) -> int:
        """Collect if CPython would have by now; returns the generation collected, or -1."""
        if not self.active:
            return -1
        c0, c1, c2 = gc.get_count()
        t0, t1, t2 = self.thresholds
        if c0 < t0:
            return -1
        generation = 2 if c2 >= t2 - 1 and c1 >= t1 - 1 else 1 if c1 >= t1 - 1 else 0
        gc.collect(generation)
        self.collections[generation] += 1
        return generation

    def exit(self) -> None:
        if self.active and self._was_enabled:
            gc.enable()
        self.active = False

    def __enter__(self) -> OutOfLoopCollector:
        self.enter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.exit()
