"""Process plumbing shared by `mof sim` and the tests (pure Python, no rclpy).

- `held_domain_id`: a ROS_DOMAIN_ID that no other process on this machine holds, kept with a
  file lock for as long as the caller needs it, so concurrent runs (two `mof sim`, a test run
  beside a main job) never see each other's DDS traffic.
- `stop_process`: SIGINT (a node's clean stop), wait, then SIGKILL, by the child's own PID.
"""

from __future__ import annotations

import fcntl
import os
import random
import signal
import subprocess
from collections.abc import Iterable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

DOMAIN_LOCK_DIR = Path(os.environ.get("MOF_DOMAIN_LOCK_DIR", "/tmp/mof-ros-domains"))


@contextmanager
def held_domain_id(candidates: Iterable[int], lock_dir: Path = DOMAIN_LOCK_DIR) -> Iterator[int]:
    """Yield a domain id from `candidates` (tried in random order) locked for this process."""
    lock_dir.mkdir(parents=True, exist_ok=True)
    order = list(candidates)
    random.shuffle(order)
    for domain in order:
        handle = open(lock_dir / f"{domain}.lock", "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        try:
            yield domain
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()
        return
    raise RuntimeError(f"no free ROS_DOMAIN_ID among {min(order)}..{max(order)}" if order else "no candidate domain ids")


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> int | None:
    """SIGINT, wait up to `timeout`, then SIGKILL. Returns the exit code."""
    if proc.poll() is None:
        with suppress(ProcessLookupError):
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    return proc.returncode
