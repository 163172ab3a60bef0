"""Helpers for tests that start real ROS 2 processes.

Every process gets the caller's `ros_env` (loopback discovery, a private ROS_DOMAIN_ID) and is
stopped by its own PID, SIGINT first, then SIGKILL, also when the test fails.
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from mof_ros.processes import stop_process

REPO_ROOT = Path(__file__).resolve().parents[2]
INSTALL_LIB = REPO_ROOT / "install" / "mof_ros" / "lib" / "mof_ros"


def executable(name: str) -> str:
    """Path of a node executable as `ros2 run mof_ros <name>` would find it."""
    path = INSTALL_LIB / name
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: run scripts/setup")
    return str(path)


@contextmanager
def processes(*commands: Sequence[str], env: dict[str, str], log_dir: Path) -> Iterator[list[subprocess.Popen]]:
    """Start each command as its own process (stdout+stderr to a log file) and stop them all after."""
    procs: list[subprocess.Popen] = []
    log_dir.mkdir(parents=True, exist_ok=True)
    try:
        for i, cmd in enumerate(commands):
            log = open(log_dir / f"proc{i}-{Path(cmd[0]).name}.log", "wb")
            procs.append(subprocess.Popen(list(cmd), env=env, stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT))
            log.close()
        yield procs
    finally:
        for proc in reversed(procs):
            stop_process(proc)


def read_logs(log_dir: Path) -> str:
    return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')}" for p in sorted(log_dir.glob("*.log")))


def wait_for_nodes(domain_id: int, names: Sequence[str], timeout: float = 30.0) -> set[str]:
    """Wait until every node name in `names` is visible in the ROS graph of `domain_id`."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        node = rclpy.create_node("mof_test_graph_probe", context=context)
        deadline = time.monotonic() + timeout
        seen: set[str] = set()
        while time.monotonic() < deadline:
            seen = set(node.get_node_names())
            if set(names) <= seen:
                return seen
            time.sleep(0.2)
        raise TimeoutError(f"nodes {sorted(set(names) - seen)} did not appear within {timeout} s (seen: {sorted(seen)})")
    finally:
        context.try_shutdown()


def env_with(env: dict[str, str], **extra: str) -> dict[str, str]:
    out = dict(env)
    out.update(extra)
    out.setdefault("PYTHONUNBUFFERED", "1")
    assert out["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    return out


__all__ = ["INSTALL_LIB", "REPO_ROOT", "env_with", "executable", "processes", "read_logs", "stop_process", "wait_for_nodes"]
