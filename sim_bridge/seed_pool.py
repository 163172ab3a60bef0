"""Run one function over episode seeds, here or in a pool of spawn processes.

`mof demos` and `mof rollout` share it: each builds its simulator (and policy) once per process in
an initializer, then maps seeds to results. With one worker everything runs in this process (no
pickling, tracebacks as usual); with more, in ``spawn`` processes (MuJoCo, torch and rclpy state do
not survive a fork). ``ordered``: results in seed order (the demo store must not depend on which
worker finished first); otherwise as they finish (a progress bar that moves).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

Result = TypeVar("Result")


def map_seeds(
    initializer: Callable[..., None],
    initargs: tuple[Any, ...],
    run_seed: Callable[[int], Result],
    seeds: Sequence[int],
    workers: int,
    ordered: bool,
    finalize: Callable[[], None] | None = None,
) -> Iterator[Result]:
    """Yield ``run_seed(s)`` for each seed, after ``initializer(*initargs)`` in each process.

    ``finalize`` runs in this process after the inline case (a pool's processes end with it).
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if workers == 1 or len(seeds) == 1:
        initializer(*initargs)
        try:
            yield from (run_seed(s) for s in seeds)
        finally:
            if finalize is not None:
                finalize()
        return
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(min(workers, len(seeds)), initializer=initializer, initargs=initargs) as pool:
        yield from (pool.imap if ordered else pool.imap_unordered)(run_seed, seeds)
