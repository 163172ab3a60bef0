"""Helpers for tests that start real ROS 2 processes.

Every process gets the caller's `ros_env` (loopback discovery, a private ROS_DOMAIN_ID) and is
stopped by its own PID, SIGINT first, then SIGKILL, also when the test fails.
"""

from __future__ import annotations

import subprocess
import threading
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


class RosProbe:
    """The test's own rclpy node on ``domain_id``: a private Context (so tests never share the
    global one), the node, and a single-threaded executor that has it. ``sim_time``: the node's
    clock is /clock; ``args``: its command line (``--ros-args ...``). Spin it from the test
    (``probe.executor.spin_once``) or in a background thread (`spin_in_background`); `close`
    (or leaving the ``with`` block) stops the thread, destroys the node and shuts the context down.
    """

    def __init__(self, domain_id: int, name: str, *, sim_time: bool = False, args: Sequence[str] | None = None) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter

        self.context = Context()
        rclpy.init(args=list(args) if args is not None else None, context=self.context, domain_id=domain_id)
        try:
            overrides = [Parameter("use_sim_time", Parameter.Type.BOOL, True)] if sim_time else None
            self.node = rclpy.create_node(name, context=self.context, parameter_overrides=overrides)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except BaseException:
            self.context.try_shutdown()
            raise
        self._thread: threading.Thread | None = None

    def spin_in_background(self) -> None:
        """Run the executor in a daemon thread until `close` (callbacks then run on that thread)."""
        assert self._thread is None, "already spinning"
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        self.context.try_shutdown()

    def __enter__(self) -> RosProbe:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_for_nodes(domain_id: int, names: Sequence[str], timeout: float = 30.0) -> set[str]:
    """Wait until every node name in `names` is visible in the ROS graph of `domain_id`."""
    with RosProbe(domain_id, "mof_test_graph_probe") as probe:
        deadline = time.monotonic() + timeout
        seen: set[str] = set()
        while time.monotonic() < deadline:
            seen = set(probe.node.get_node_names())
            if set(names) <= seen:
                return seen
            time.sleep(0.2)
        raise TimeoutError(f"nodes {sorted(set(names) - seen)} did not appear within {timeout} s (seen: {sorted(seen)})")


def env_with(env: dict[str, str], **extra: str) -> dict[str, str]:
    out = dict(env)
    out.update(extra)
    out.setdefault("PYTHONUNBUFFERED", "1")
    assert out["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    return out


__all__ = ["INSTALL_LIB", "REPO_ROOT", "RosProbe", "env_with", "executable", "processes", "read_logs", "stop_process", "wait_for_nodes"]
