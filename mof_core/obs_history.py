"""Observation history: time-stamped sensor streams aligned to the policy's observation steps.

The policy sees ``n_obs_steps`` observation steps ``dt_obs`` apart (2 steps, 0.2 s at 5 Hz). The
sensors arrive on their own clocks and rates (joint states at 100 Hz, cameras at 10 Hz), so the
history keeps a short buffer per stream and, when asked, builds the steps

    t_ref = min_s (newest stamp of stream s)            (every stream has data up to t_ref)
    t_k   = t_ref − (n_obs_steps − 1 − k) · dt_obs,     k = 0 … n_obs_steps − 1

and gives each stream's sample nearest to each t_k. A sample is accepted only when it is within
``tolerance`` of t_k; at the start of an episode a stream whose first sample is newer than t_k
is padded with that first sample (as Diffusion Policy pads the first observation window), within
``pad_limit``. The whole window is refused when it is stale: ``now − t_ref > max_age``.

Every refusal raises `ObservationError` naming the stream and the times, and changes nothing.
Nothing here imports ROS: a node converts messages to numpy and calls `add`.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from mof_core.rigid import all_finite

_NS = 1_000_000_000


class ObservationError(ValueError):
    """An observation window cannot be built: a stream is missing, misaligned or stale."""


@dataclass(frozen=True)
class ObservationHistoryConfig:
    """How streams are aligned and when a window is refused (times in seconds).

    - ``n_obs_steps``: observation steps per window (the policy's T_obs, 2 in the paper).
    - ``dt_obs``: spacing of the steps (the action dt of the training data, 0.2 s).
    - ``tolerance``: largest |stamp − t_k| accepted for a sample (default: half of ``dt_obs``).
    - ``max_age``: largest ``now − t_ref`` accepted: older observations are stale.
    - ``buffer_duration``: how far back samples are kept (must cover the window).
    - ``pad_limit``: how far before a stream's first sample a step may be padded with it.
    """

    n_obs_steps: int = 2
    dt_obs: float = 0.2
    tolerance: float | None = None
    max_age: float = 0.5
    buffer_duration: float = 2.0
    pad_limit: float | None = None

    def __post_init__(self) -> None:
        if self.n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {self.n_obs_steps}")
        if not self.dt_obs > 0:
            raise ValueError(f"dt_obs must be > 0 s, got {self.dt_obs}")
        if self.tolerance is not None and not self.tolerance > 0:
            raise ValueError(f"tolerance must be > 0 s, got {self.tolerance}")
        if not self.max_age > 0:
            raise ValueError(f"max_age must be > 0 s, got {self.max_age}")
        if self.pad_limit is not None and self.pad_limit < 0:
            raise ValueError(f"pad_limit must be >= 0 s, got {self.pad_limit}")
        window = (self.n_obs_steps - 1) * self.dt_obs + self.effective_tolerance
        if self.buffer_duration < window:
            raise ValueError(
                f"buffer_duration {self.buffer_duration} s is shorter than the observation window {window} s"
            )

    @property
    def effective_tolerance(self) -> float:
        return 0.5 * self.dt_obs if self.tolerance is None else self.tolerance

    @property
    def effective_pad_limit(self) -> float:
        return (self.n_obs_steps - 1) * self.dt_obs if self.pad_limit is None else self.pad_limit


@dataclass(frozen=True)
class ObservationWindow:
    """An aligned window: per stream an array (n_obs_steps, ...) and the stamps actually used."""

    stamp_ns: int
    step_times_ns: tuple[int, ...]
    streams: dict[str, np.ndarray]
    sample_stamps_ns: dict[str, tuple[int, ...]]


@dataclass
class _Stream:
    stamps: list[int] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)


class ObservationHistory:
    """Buffers of time-stamped samples per named stream, aligned on request (see module doc)."""

    def __init__(self, streams: Iterable[str], config: ObservationHistoryConfig | None = None) -> None:
        names = list(streams)
        if not names:
            raise ValueError("an observation history needs at least one stream")
        if len(set(names)) != len(names):
            raise ValueError(f"stream names must be unique, got {names}")
        self.config = config or ObservationHistoryConfig()
        self._streams: dict[str, _Stream] = {n: _Stream() for n in names}
        self._shapes: dict[str, tuple[int, ...]] = {}

    @property
    def stream_names(self) -> tuple[str, ...]:
        return tuple(self._streams)

    def newest_stamp_ns(self, stream: str) -> int | None:
        """Stamp of the newest sample of ``stream`` or None when it has none."""
        s = self._stream(stream)
        return s.stamps[-1] if s.stamps else None

    def clear(self) -> None:
        """Forget every sample (after an episode reset)."""
        for s in self._streams.values():
            s.stamps.clear()
            s.values.clear()
        self._shapes.clear()

    def add(self, stream: str, stamp_ns: int, value: np.ndarray) -> None:
        """Insert a sample. Refuses a non-finite value or one whose shape differs from earlier ones.

        Samples may arrive slightly out of order; they are kept sorted, and a sample with the
        stamp of one already held replaces it. A sample older than the stream's newest by more
        than ``max_age`` cannot be a late message of a live stream: the clock jumped back (a sim
        reset rewinds sim time), so the stream is cleared first and restarts from this sample.
        """
        s = self._stream(stream)
        value = np.array(value, copy=True)
        if value.dtype.kind == "f" and not all_finite(value):
            raise ObservationError(f"stream {stream!r}: sample at {stamp_ns} ns has non-finite values")
        shape = self._shapes.get(stream)
        if shape is not None and value.shape != shape:
            raise ObservationError(f"stream {stream!r}: sample shape {value.shape} differs from {shape}")
        stamp_ns = int(stamp_ns)
        keep_ns = int(self.config.buffer_duration * _NS)
        if s.stamps and stamp_ns < s.stamps[-1] - int(self.config.max_age * _NS):
            s.stamps.clear()
            s.values.clear()
        self._shapes[stream] = value.shape
        i = bisect.bisect_left(s.stamps, stamp_ns)
        if i < len(s.stamps) and s.stamps[i] == stamp_ns:
            s.values[i] = value
        else:
            s.stamps.insert(i, stamp_ns)
            s.values.insert(i, value)
        cut = bisect.bisect_left(s.stamps, s.stamps[-1] - keep_ns)
        if cut > 0:
            del s.stamps[:cut]
            del s.values[:cut]

    def window(self, now_ns: int, streams: Iterable[str] | None = None) -> ObservationWindow:
        """Build the aligned window for ``streams`` (default all) at time ``now_ns``.

        Raises `ObservationError` naming the stream when one has no samples, when the newest
        common time is older than ``max_age``, or when no sample lies within ``tolerance`` of a
        step (and padding does not apply).
        """
        cfg = self.config
        names = list(self._streams) if streams is None else list(streams)
        for name in names:
            if not self._stream(name).stamps:
                raise ObservationError(f"no {name!r} observation received yet")
        newest = {n: self._streams[n].stamps[-1] for n in names}
        t_ref = min(newest.values())
        limiting = min(newest, key=lambda n: newest[n])
        age = (int(now_ns) - t_ref) / _NS
        if age < -cfg.effective_tolerance:
            raise ObservationError(
                f"observations are {-age:.3f} s ahead of the clock (newest common stamp {t_ref / _NS:.3f} s, "
                f"now {int(now_ns) / _NS:.3f} s): the clock jumped back"
            )
        if age > cfg.max_age:
            raise ObservationError(
                f"observations too old: newest {limiting!r} is {age:.3f} s old (max_age {cfg.max_age} s)"
            )
        dt_ns = round(cfg.dt_obs * _NS)
        tol_ns = round(cfg.effective_tolerance * _NS)
        pad_ns = round(cfg.effective_pad_limit * _NS)
        times = tuple(t_ref - (cfg.n_obs_steps - 1 - k) * dt_ns for k in range(cfg.n_obs_steps))
        out: dict[str, np.ndarray] = {}
        used: dict[str, tuple[int, ...]] = {}
        for name in names:
            s = self._streams[name]
            picked: list[int] = []
            for t in times:
                j = self._nearest(s.stamps, t)
                err = abs(s.stamps[j] - t)
                if err > tol_ns and not (j == 0 and t < s.stamps[0] and s.stamps[0] - t <= pad_ns + tol_ns):
                    raise ObservationError(
                        f"stream {name!r} has no sample within {cfg.effective_tolerance:.3f} s of the "
                        f"observation step at {t / _NS:.3f} s (nearest at {s.stamps[j] / _NS:.3f} s)"
                    )
                picked.append(j)
            out[name] = np.stack([s.values[j] for j in picked])
            used[name] = tuple(s.stamps[j] for j in picked)
        return ObservationWindow(stamp_ns=t_ref, step_times_ns=times, streams=out, sample_stamps_ns=used)

    def _stream(self, name: str) -> _Stream:
        try:
            return self._streams[name]
        except KeyError:
            raise ObservationError(f"unknown stream {name!r}; known: {list(self._streams)}") from None

    @staticmethod
    def _nearest(stamps: list[int], t: int) -> int:
        i = bisect.bisect_left(stamps, t)
        if i == 0:
            return 0
        if i == len(stamps):
            return len(stamps) - 1
        return i if stamps[i] - t < t - stamps[i - 1] else i - 1

