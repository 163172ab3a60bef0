"""`sim_bridge.seed_pool.map_seeds`: the same results inline and in spawn processes."""

from __future__ import annotations

import os

import pytest

from sim_bridge.seed_pool import map_seeds

_STATE: dict[str, int] = {}


def _init(offset: int) -> None:
    _STATE["offset"] = offset
    _STATE["pid"] = os.getpid()


def _run(seed: int) -> tuple[int, int]:
    return seed * seed + _STATE["offset"], _STATE["pid"]


def test_inline_runs_here_in_order_and_finalizes() -> None:
    closed: list[bool] = []
    out = list(map_seeds(_init, (7,), _run, [3, 1, 2], workers=1, ordered=True, finalize=lambda: closed.append(True)))
    assert [v for v, _ in out] == [16, 8, 11]
    assert {pid for _, pid in out} == {os.getpid()}
    assert closed == [True]


def test_a_pool_initializes_each_process_and_keeps_seed_order_when_asked() -> None:
    seeds = list(range(12))
    out = list(map_seeds(_init, (5,), _run, seeds, workers=2, ordered=True))
    assert [v for v, _ in out] == [s * s + 5 for s in seeds]
    assert os.getpid() not in {pid for _, pid in out}  # ran in the spawned workers
    unordered = list(map_seeds(_init, (5,), _run, seeds, workers=2, ordered=False))
    assert sorted(v for v, _ in unordered) == [s * s + 5 for s in seeds]


def test_no_workers_is_refused() -> None:
    with pytest.raises(ValueError, match="workers must be >= 1"):
        list(map_seeds(_init, (0,), _run, [1], workers=0, ordered=True))
