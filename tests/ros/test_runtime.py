"""run_node's stop on SIGINT, in a real process with a real rclpy node: the signal ends the spin
between callbacks, never inside one, and one that comes while the node is being built stops it
before it spins; exit 0, no traceback."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from mof_ros.processes import stop_process
from tests.ros.rosutil import REPO_ROOT

pytestmark = pytest.mark.ros

# a node whose timer callback is busy in Python 90 % of the time, logging when it begins and ends;
# with BUILD_S > 0 its constructor sleeps that long first (the SIGINT comes then)
_NODE = r"""
import sys, time
from pathlib import Path
from rclpy.node import Node
from mof_ros.runtime import run_node

trace, build_s = Path(sys.argv[1]), float(sys.argv[2])

class Busy(Node):
    def __init__(self):
        super().__init__("mof_test_busy")
        with trace.open("a") as f:
            f.write("building\n")
        time.sleep(build_s)
        with trace.open("a") as f:
            f.write("built\n")
        self.create_timer(0.02, self.work)

    def work(self):
        with trace.open("a") as f:
            f.write("begin\n")
        t = time.monotonic()
        while time.monotonic() - t < 0.18:
            sum(range(1000))
        with trace.open("a") as f:
            f.write("end\n")

sys.exit(run_node(Busy, ["busy"]))
"""


def _wait_for(trace: Path, line: str, proc: subprocess.Popen, log: Path, count: int = 1, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while (trace.read_text().splitlines().count(line) if trace.exists() else 0) < count:
        assert proc.poll() is None, log.read_text()
        assert time.monotonic() < deadline, f"no {line!r} within {timeout} s"
        time.sleep(0.01)


def _interrupted(build_s: float, line: str, count: int, env: dict[str, str], tmp_path: Path) -> tuple[int | None, str, list[str]]:
    """Start the node, SIGINT it once `line` is in its trace `count` times (`stop_process`: SIGKILL
    if it is not gone 30 s later, also when the test fails); its exit code, output and trace."""
    trace, log = tmp_path / "trace.txt", tmp_path / "node.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-c", _NODE, str(trace), str(build_s)], env=env, cwd=REPO_ROOT,
                                stdout=out, stderr=subprocess.STDOUT)
    try:
        _wait_for(trace, line, proc, log, count)
        code = stop_process(proc, timeout=30.0)
    finally:
        stop_process(proc)
    return code, log.read_text(), trace.read_text().splitlines()


def test_sigint_ends_the_spin_between_callbacks(ros_env: dict[str, str], tmp_path: Path) -> None:
    # the SIGINT comes inside the third callback (busy 0.18 s of every 0.2 s)
    code, output, lines = _interrupted(0.0, "begin", 3, ros_env, tmp_path)
    assert code == 0 and "Traceback" not in output, output
    # every callback that began also ended: the stop waited for it (a KeyboardInterrupt cut it short)
    assert lines.count("begin") >= 3 and lines.count("begin") == lines.count("end"), lines
    assert lines[-1] == "end"


def test_sigint_while_the_node_is_built_stops_it_before_it_spins(ros_env: dict[str, str], tmp_path: Path) -> None:
    code, output, lines = _interrupted(2.0, "building", 1, ros_env, tmp_path)
    assert code == 0 and "Traceback" not in output, output
    assert lines == ["building", "built"]  # built to the end, never spun
