"""The episode loop of `mof sim`: reset the stack, let the policy run, score each episode in sim time.

Each episode:

1. set the sim's ``seed`` parameter when the run has ``--seed`` (else the sim takes the next
   held-out evaluation seed), and call ``/sim/reset_episode``. The sim rewinds its clock for the
   new episode; every node handles that jump itself (the controller clears its time-stamped
   histories and holds idle, the policy drops what it planned on the old clock), so no node is
   restarted;
2. wait until this process's clock shows the reset (its first /clock after it), then reset the
   policy's observation history (``/mof/reset``) and the controller's guard
   (``/wbc/reset_guard``);
3. poll ``/sim/task_success`` every 0.25 s of sim time until success or the time limit (sim
   seconds). Wall-clock bounds here are liveness timeouts only (a node that stopped), never a
   measure of speed.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

from mof_ros.sim_client import (
    GUARD_RESET_SERVICE,
    POLICY_RESET_SERVICE,
    SIM_RESET_SERVICE,
    SIM_SUCCESS_SERVICE,
    SimClient,
)

#: sim time between two success checks (ns).
POLL_NS = 250_000_000


@dataclass
class EpisodeResult:
    index: int
    seed: int | None
    success: bool
    sim_duration: float
    start_ns: int
    end_ns: int
    chunks: int
    wall_duration: float = 0.0
    #: wall-clock (the recording's log time) start and end, ns since the epoch
    log_start_ns: int = 0
    log_end_ns: int = 0
    #: /wbc/status transitions into ``latched`` during the episode
    guard_latches: int = 0
    #: max wrist force norm (N) over both wrists during the episode
    peak_wrist_force_n: float = 0.0


def wait_sim_time(client: SimClient, until_ns: int, alive: Callable[[], None], wall_timeout: float) -> None:
    """Until the client's (sim) clock reaches ``until_ns``; TimeoutError when it stops advancing."""
    deadline = time.monotonic() + wall_timeout
    while client.now_ns() < until_ns:
        alive()
        if time.monotonic() > deadline:
            raise TimeoutError("sim time stopped advancing (is sim_bridge_node running?)")
        time.sleep(0.02)


def wait_for_reset_clock(client: SimClient, before_ns: int, alive: Callable[[], None], timeout: float = 60.0) -> None:
    """Until the client's clock shows the reset: it went back behind ``before_ns``, or moved on 0.2 s."""
    deadline = time.monotonic() + timeout
    while True:
        alive()
        now = client.now_ns()
        if now < before_ns or now > before_ns + 200_000_000:
            return
        if time.monotonic() > deadline:
            raise TimeoutError("no /clock after the sim reset (is sim_bridge_node running?)")
        time.sleep(0.01)


def seed_from(message: str) -> int | None:
    """The seed the sim reports in its reset answer (``... seed 1000003 ...``), if any."""
    words = message.replace("=", " ").replace(":", " ").replace(",", " ").split()
    for a, b in itertools.pairwise(words):
        if a.lower() == "seed" and b.lstrip("-").isdigit():
            return int(b)
    return None


def run_episode(index: int, client: SimClient, time_limit: float, alive: Callable[[], None],
                seed: int | None = None) -> EpisodeResult:
    """One episode (see module doc); ``seed`` None: the sim's next held-out seed."""
    if seed is not None:
        client.set_sim_seed(seed)
    before_ns = client.now_ns()
    ok, reset_message = client.call(SIM_RESET_SERVICE)
    if not ok:
        raise RuntimeError(f"{SIM_RESET_SERVICE} failed: {reset_message}")
    wait_for_reset_clock(client, before_ns, alive)
    for service in (POLICY_RESET_SERVICE, GUARD_RESET_SERVICE):
        ok, message = client.call(service)
        if not ok:
            raise RuntimeError(f"{service} failed: {message}")
    client.mark()
    start_ns = client.now_ns()
    log_start_ns = time.time_ns()
    wall_start = time.monotonic()
    success = False
    # liveness bound: the sim paces itself to real time; allow it to be 10x slower before giving up
    wall_deadline = wall_start + 10.0 * time_limit + 60.0
    while True:
        alive()
        now = client.now_ns()
        if client.call(SIM_SUCCESS_SERVICE)[0]:
            success, end_ns = True, now
            break
        if now - start_ns >= time_limit * 1e9:
            end_ns = now
            break
        if time.monotonic() > wall_deadline:
            raise TimeoutError(f"episode {index} did not reach its time limit of {time_limit} s of sim time")
        wait_sim_time(client, now + POLL_NS, alive, wall_timeout=60.0)
    counted = client.mark()
    return EpisodeResult(
        index=index, seed=seed_from(reset_message),
        success=success, sim_duration=(end_ns - start_ns) / 1e9, start_ns=start_ns, end_ns=end_ns,
        chunks=counted.chunks, wall_duration=time.monotonic() - wall_start, log_start_ns=log_start_ns,
        log_end_ns=time.time_ns(), guard_latches=counted.guard_latches, peak_wrist_force_n=counted.peak_wrist_force_n,
    )


def run_episodes(client: SimClient, episodes: int, time_limit: float, alive: Callable[[], None],
                 progress: Callable[[str], None], first_seed: int | None = None) -> list[EpisodeResult]:
    """``episodes`` episodes; each result also goes into the recording as an ``episode`` metadata record."""
    results: list[EpisodeResult] = []
    for i in range(episodes):
        result = run_episode(i, client, time_limit, alive, None if first_seed is None else first_seed + i)
        results.append(result)
        if client.recorder is not None:
            client.recorder.add_metadata("episode", {k: json.dumps(v) for k, v in asdict(result).items()})
        progress(f"episode {i + 1}/{episodes} (seed {result.seed}): {'success' if result.success else 'failure'} after "
                 f"{result.sim_duration:.1f} s sim time, {result.chunks} chunks, {result.guard_latches} guard latches, "
                 f"peak wrist force {result.peak_wrist_force_n:.1f} N")
    return results
