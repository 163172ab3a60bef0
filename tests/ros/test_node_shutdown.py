"""Each node executable, started as `ros2 run` would start it, joins the ROS graph and stops
cleanly on SIGINT: exit code 0 and no traceback (Jazzy's ExternalShutdownException handled)."""

from __future__ import annotations

import signal
import subprocess

import pytest

from tests.ros.rosutil import executable, wait_for_nodes

pytestmark = pytest.mark.ros

# policy_node needs a checkpoint to start; its SIGINT stop is covered in test_policy_node.py.
NODES = {"controller_node": "controller_node", "sim_bridge_node": "sim_bridge_node"}


@pytest.mark.parametrize("exe", sorted(NODES))
def test_node_stops_cleanly_on_sigint(exe: str, ros_env: dict[str, str], ros_domain_id: int) -> None:
    proc = subprocess.Popen([executable(exe), "--ros-args", "-p", "use_sim_time:=false"], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_nodes(ros_domain_id, [NODES[exe]], timeout=60)
        proc.send_signal(signal.SIGINT)
        output, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, output
    assert "Traceback" not in output, output
