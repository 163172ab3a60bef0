"""Each node executable, started as `ros2 run` would start it, joins the ROS graph and stops
cleanly on SIGINT: exit code 0 and no traceback (Jazzy's ExternalShutdownException handled)."""

from __future__ import annotations

import signal
import subprocess

import pytest

from tests.ros._checkpoint import loop_checkpoint
from tests.ros.rosutil import executable, wait_for_nodes

pytestmark = pytest.mark.ros

NODES = ("controller_node", "policy_node", "sim_bridge_node")


@pytest.mark.parametrize("exe", NODES)
def test_node_stops_cleanly_on_sigint(exe: str, ros_env: dict[str, str], ros_domain_id: int,
                                      tmp_path_factory: pytest.TempPathFactory) -> None:
    args = [executable(exe), "--ros-args", "-p", "use_sim_time:=false"]
    if exe == "policy_node":  # it refuses to start without a checkpoint that loads
        args += ["-p", f"checkpoint:={loop_checkpoint(tmp_path_factory.getbasetemp())}"]
    proc = subprocess.Popen(args, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_nodes(ros_domain_id, [exe], timeout=60)
        proc.send_signal(signal.SIGINT)
        output, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, output
    assert "Traceback" not in output, output
