"""mof_ros.processes and mof_ros.supervisor: private domain ids are exclusive, children are stopped
by PID, and children die with their supervisor (death signal, watchdog pipe) when it is SIGKILLed.

The bounds on how long a child may take to go are liveness timeouts (generous: the machine is
shared), not speed assertions; the times measured are printed (docs/loop.md has figures). Each
"dies" test has a control that shows the mechanism under test is what kills the child.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mof_ros.processes import held_domain_id, process_alive, stop_process, watch_parent
from tests.ros.rosutil import REPO_ROOT, RosProbe, wait_for_nodes

#: liveness timeout for a child to go after its supervisor was killed (s): issue 13 asks for 5 s,
#: measured 0.03-0.7 s for the nodes; the margin is for a loaded machine, the figure is printed.
GONE_TIMEOUT = 15.0


def test_a_held_domain_is_not_handed_out_twice(tmp_path: Path) -> None:
    with held_domain_id([42, 43], lock_dir=tmp_path) as first:
        with held_domain_id([42, 43], lock_dir=tmp_path) as second:
            assert {first, second} == {42, 43}
            with pytest.raises(RuntimeError, match="no free ROS_DOMAIN_ID"):
                with held_domain_id([42, 43], lock_dir=tmp_path):
                    pass
    with held_domain_id([42], lock_dir=tmp_path) as again:  # released on exit
        assert again == 42


def test_stop_process_interrupts_then_kills(tmp_path: Path) -> None:
    # each child says "ready" once its SIGINT disposition is in place (no sleep to "let it start")
    # Python's own SIGINT handler set explicitly: a child inherits SIG_IGN for SIGINT when the suite
    # runs as a background job of a non-interactive shell (`nohup … &`), and would then be killed
    polite = subprocess.Popen([sys.executable, "-c", "import signal, time\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n"
                               "try:\n print('ready', flush=True)\n time.sleep(60)\n"
                               "except KeyboardInterrupt:\n raise SystemExit(0)"], stdout=subprocess.PIPE, text=True)
    stubborn = subprocess.Popen([sys.executable, "-c", "import signal, time, sys\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\nprint('ready', flush=True)\ntime.sleep(60)"],
                                stdout=subprocess.PIPE, text=True)
    try:
        for proc in (polite, stubborn):
            assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        assert stop_process(polite, timeout=30) == 0
        assert stop_process(stubborn, timeout=1) == -9  # ignored SIGINT: killed
    finally:
        for proc in (polite, stubborn):
            if proc.poll() is None:
                proc.kill()


def _wait_gone(pids: list[int], timeout: float = GONE_TIMEOUT) -> float:
    """Seconds until every pid is gone; AssertionError naming the live ones after ``timeout``."""
    start = time.monotonic()
    while any(process_alive(p) for p in pids):
        alive = [p for p in pids if process_alive(p)]
        assert time.monotonic() - start < timeout, f"still running {timeout} s after the supervisor died: {alive}"
        time.sleep(0.05)
    return time.monotonic() - start


#: a supervisor process: starts one sleeping child (stdout to argv[1]) the way argv[2] says, prints its pid;
#: "pipe_hung": the child ignores SIGTERM (its stop hangs) and has a 1 s watchdog grace
SUPERVISOR = r"""
import os, subprocess, sys, time
from mof_ros.processes import ParentPipe, die_with_parent
log, how = sys.argv[1], sys.argv[2]
watch = "signal.signal(signal.SIGTERM, signal.SIG_IGN)\nwatch_parent(grace_s=1.0)" if how == "pipe_hung" else "watch_parent()"
child = f"import signal, time\nfrom mof_ros.processes import watch_parent\n{watch}\nprint('ready', flush=True)\ntime.sleep(600)"
kwargs = {}
if how == "death_signal":
    kwargs["preexec_fn"] = die_with_parent()
elif how in ("pipe", "pipe_hung"):
    pipe = ParentPipe()
    kwargs.update(env=pipe.child_env(dict(os.environ)), pass_fds=pipe.pass_fds)
proc = subprocess.Popen([sys.executable, "-c", child], stdout=open(log, "w"), stderr=subprocess.STDOUT, **kwargs)
print(proc.pid, flush=True)
time.sleep(600)
"""


def _child_of_a_killed_supervisor(how: str, log: Path) -> int:
    """Start `SUPERVISOR` with ``how``; once its child runs (alive while the supervisor lives), SIGKILL the
    supervisor. Returns the child's pid."""
    sup = subprocess.Popen([sys.executable, "-c", SUPERVISOR, str(log), how], stdout=subprocess.PIPE, text=True,
                           cwd=REPO_ROOT)
    try:
        assert sup.stdout is not None
        pid = int(sup.stdout.readline())
        deadline = time.monotonic() + 60
        while "ready" not in log.read_text():  # the child runs (its watchdog started)
            assert time.monotonic() < deadline and process_alive(pid), log.read_text()
            time.sleep(0.05)
        assert process_alive(pid)
    finally:
        sup.send_signal(signal.SIGKILL)
        sup.wait()
    return pid


@pytest.mark.parametrize("how", ["death_signal", "pipe"])
def test_a_child_dies_with_its_supervisor(how: str, tmp_path: Path) -> None:
    """Each mechanism alone takes the child down when the supervisor is SIGKILLed; without either it lives on."""
    logs = {variant: tmp_path / f"{variant}.log" for variant in (how, "neither")}
    pids = {variant: _child_of_a_killed_supervisor(variant, log) for variant, log in logs.items()}
    try:
        _wait_gone([pids[how]])
        if how == "pipe":  # the watchdog said why
            assert "is gone: stopping" in logs[how].read_text()
        # the control: a child started with neither mechanism outlives the killed supervisor
        time.sleep(1.0)
        assert process_alive(pids["neither"])
    finally:
        for pid in pids.values():
            if process_alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_the_watchdog_ends_a_child_whose_stop_hangs(tmp_path: Path) -> None:
    """A child that ignores the watchdog's SIGTERM (a clean stop that never ends) is ended by the hard exit,
    which first prints where each thread was."""
    log = tmp_path / "hung.log"
    pid = _child_of_a_killed_supervisor("pipe_hung", log)
    try:
        took = _wait_gone([pid])
    finally:
        if process_alive(pid):
            os.kill(pid, signal.SIGKILL)
    print(f"hung child gone {took:.2f} s after the supervisor's SIGKILL (grace 1 s)")
    text = log.read_text()
    assert "is gone: stopping (hard exit in 1 s" in text, text
    assert "Timeout (0:00:01)!" in text and "most recent call first" in text, text  # faulthandler's dump, then _exit
    read_fd, write_fd = os.pipe()
    try:
        with pytest.raises(ValueError, match="grace_s"):
            watch_parent(read_fd, grace_s=0.0)
    finally:
        os.close(read_fd)
        os.close(write_fd)


#: a supervisor of real nodes: `NodeProcesses` with the stack's simulator and controller; prints their pids
NODE_SUPERVISOR = r"""
import json, os, sys, time
from pathlib import Path
from mof_ros import stack
from mof_ros.supervisor import NodeProcesses
names = ("sim_bridge_node", "controller_node")
commands = {n: [*stack.node(n).executable(), *stack.node(n).ros_args(sim=True), *(["-p", "low_dim:=true"] if n == "sim_bridge_node" else [])]
            for n in names}
nodes = NodeProcesses(commands, dict(os.environ), Path(sys.argv[1]))
nodes.start()
print(json.dumps(nodes.pids()), flush=True)
time.sleep(600)
"""


def _wait_spinning(domain_id: int, timeout: float) -> None:
    """Until /clock (sim_bridge_node) and /wbc/status (controller_node) each delivered a message."""
    from mof_msgs.msg import ControllerStatus
    from rosgraph_msgs.msg import Clock

    with RosProbe(domain_id, "mof_test_spinning_probe") as probe:
        seen: set[str] = set()
        probe.node.create_subscription(Clock, "/clock", lambda _m: seen.add("/clock"), 10)
        probe.node.create_subscription(ControllerStatus, "/wbc/status", lambda _m: seen.add("/wbc/status"), 10)
        deadline = time.monotonic() + timeout  # liveness only
        while len(seen) < 2:
            assert time.monotonic() < deadline, f"only {sorted(seen)} within {timeout} s"
            probe.executor.spin_once(timeout_sec=0.1)


@pytest.mark.ros
def test_nodes_die_when_their_supervisor_is_sigkilled(ros_env: dict[str, str], ros_domain_id: int,
                                                      tmp_path: Path) -> None:
    sup = subprocess.Popen([sys.executable, "-c", NODE_SUPERVISOR, str(tmp_path / "logs")], env=ros_env,
                           stdout=subprocess.PIPE, text=True, cwd=REPO_ROOT)
    pids: dict[str, int] = {}
    try:
        assert sup.stdout is not None
        pids = json.loads(sup.stdout.readline())
        wait_for_nodes(ros_domain_id, list(pids), timeout=90)  # both are in the graph ...
        _wait_spinning(ros_domain_id, timeout=180)  # ... and built and spinning (they publish)
        assert all(process_alive(p) for p in pids.values())
    finally:
        sup.send_signal(signal.SIGKILL)
        sup.wait()
    try:
        took = _wait_gone(list(pids.values()))
    finally:
        for pid in pids.values():
            if process_alive(pid):
                os.kill(pid, signal.SIGKILL)
    print(f"nodes gone {took:.2f} s after the supervisor's SIGKILL")
    logs = "\n".join(p.read_text(errors="replace") for p in sorted((tmp_path / "logs").glob("*.log")))
    assert "Traceback" not in logs and "fatal" not in logs, logs  # their own clean shutdown (SIGTERM), not a crash
    assert "Timeout (" not in logs, logs  # a spinning node stops by itself, not by the watchdog's hard exit
