"""policy_node in its own process: chunks and router weights from a real checkpoint, staleness,
a checkpoint that is missing, /mof/reset, and a clean SIGINT stop."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mof_ros import messages as m
from tests.ros._checkpoint import loop_checkpoint
from tests.ros.rosutil import REPO_ROOT, RosProbe, executable, stop_process

pytestmark = pytest.mark.ros
PUBLISHER = str(REPO_ROOT / "tests" / "ros" / "_sensor_publisher.py")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:  # type: ignore[no-untyped-def]
    return loop_checkpoint(tmp_path_factory.getbasetemp())


class Listener:
    """Collects /mof/action_chunk and /mof/router_weights in this process (real rclpy)."""

    def __init__(self, domain_id: int) -> None:
        from mof_msgs.msg import ActionChunk, RouterWeights

        self.ros = RosProbe(domain_id, "mof_test_policy_listener")
        self.node = self.ros.node
        self.chunks: list[tuple[float, m.ActionChunkData]] = []
        self.weights: list[m.RouterWeightsData] = []
        self.node.create_subscription(ActionChunk, "/mof/action_chunk",
                                      lambda msg: self.chunks.append((time.time(), m.action_chunk_from_msg(msg))), 10)
        self.node.create_subscription(RouterWeights, "/mof/router_weights",
                                      lambda msg: self.weights.append(m.router_weights_from_msg(msg)), 10)
        self.ros.spin_in_background()

    def wait_chunks(self, n: int, timeout: float, proc: subprocess.Popen) -> None:
        deadline = time.monotonic() + timeout
        while len(self.chunks) < n or len(self.weights) < n:
            assert proc.poll() is None, "policy_node exited"
            assert time.monotonic() < deadline, f"only {len(self.chunks)} chunks within {timeout} s"
            time.sleep(0.1)

    def call_reset(self) -> tuple[bool, str]:
        from std_srvs.srv import Trigger

        client = self.node.create_client(Trigger, "/mof/reset")
        assert client.wait_for_service(timeout_sec=20.0)
        future = client.call_async(Trigger.Request())
        deadline = time.monotonic() + 20.0
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.05)
        result = future.result()
        return result.success, result.message

    def close(self) -> None:
        self.ros.close()


def _policy_node(checkpoint: Path, env: dict[str, str], log: Path, *extra: str) -> subprocess.Popen:
    cmd = [executable("policy_node"), "--ros-args", "--params-file", str(REPO_ROOT / "config" / "policy.yaml"),
           "-p", f"checkpoint:={checkpoint}", "-p", "replan_period:=0.8", "-p", "num_threads:=1", *extra]
    return subprocess.Popen(cmd, env=env, stdout=open(log, "wb"), stderr=subprocess.STDOUT, cwd=REPO_ROOT)


def test_chunks_and_router_weights_flow(checkpoint: Path, ros_env: dict[str, str], ros_domain_id: int,
                                        tmp_path: Path) -> None:
    from mof_core.train.checkpoint import load_policy

    policy = load_policy(checkpoint)
    sensors = subprocess.Popen([sys.executable, PUBLISHER, "-1"], env=ros_env, cwd=REPO_ROOT)
    node = _policy_node(checkpoint, ros_env, tmp_path / "policy.log")
    listener = Listener(ros_domain_id)
    try:
        listener.wait_chunks(3, timeout=90.0, proc=node)
        ok, message = listener.call_reset()
        assert ok and "cleared" in message
        n_before = len(listener.chunks)
        listener.wait_chunks(n_before + 1, timeout=30.0, proc=node)  # planning resumes after a reset
        node.send_signal(signal.SIGINT)
        node.wait(timeout=20)
    finally:
        listener.close()
        stop_process(node)
        stop_process(sensors)
    log = (tmp_path / "policy.log").read_text()
    assert node.returncode == 0 and "Traceback" not in log, log
    chunks = [c for _, c in listener.chunks]
    for chunk in chunks:
        assert chunk.horizon == policy.config.horizon and chunk.action_dim == 20 and chunk.dt == 0.2
        assert chunk.channel_names == tuple(policy.layout.channel_names) and chunk.frame_id == "base"
    # one chunk per replan period of the node's clock, stamped at the newest observation: a stamp
    # lags its planning time by that observation's age, one sensor interval (20 ms nominal, 22 ms
    # and more seen on a loaded machine) plus delivery, so the gaps are 0.8 s less up to that lag
    # (a node that replanned at every 0.05 s check, or every 0.4 s, still fails)
    gaps = np.diff([c.stamp_ns for c in chunks[:3]]) / 1e9
    assert np.all(gaps >= 0.8 - 0.1), gaps
    for arrival, chunk in listener.chunks:  # stamped at an observation: before it arrived (causality, not speed)
        assert arrival >= chunk.stamp_ns / 1e9
    stamps = {c.stamp_ns for c in chunks}
    for w in listener.weights:
        assert w.expert_names == ("base_rel", "left", "right", "rel_traj") and w.mode == "router"
        assert abs(w.weights.sum() - 1.0) < 1e-5 and w.per_step.shape[1] == 4
        np.testing.assert_allclose(w.weights, w.per_step[-4:].mean(axis=0), atol=1e-5)
        assert w.stamp_ns in stamps  # one router message per chunk, same stamp
    assert "inference latency" in log


STALE = "no chunk: observations too old: newest 'odom'"


def test_stale_observations_give_no_chunk(checkpoint: Path, ros_env: dict[str, str], ros_domain_id: int,
                                          tmp_path: Path) -> None:
    node = _policy_node(checkpoint, ros_env, tmp_path / "policy.log")
    listener = Listener(ros_domain_id)
    sensors = None
    try:
        # the node is up (its first log line) before the sensors start, so odometry's 4 s are seen
        deadline = time.monotonic() + 60
        while "loaded" not in (tmp_path / "policy.log").read_text():
            assert node.poll() is None and time.monotonic() < deadline, (tmp_path / "policy.log").read_text()
            time.sleep(0.2)
        sensors = subprocess.Popen([sys.executable, PUBLISHER, "4"], env=ros_env, cwd=REPO_ROOT)
        listener.wait_chunks(1, timeout=60.0, proc=node)
        # odometry stops after 4 s (then older than max_obs_age 0.5 s); joint states go on. Wait
        # (liveness only) until the node has refused twice: its warning is throttled to one per
        # 2 s, so it kept checking for > 2 s (> 2 replan periods of 0.8 s) and found odom stale.
        deadline = time.monotonic() + 120
        while (tmp_path / "policy.log").read_text().count(STALE) < 2:
            assert node.poll() is None and time.monotonic() < deadline, (tmp_path / "policy.log").read_text()
            time.sleep(0.2)
    finally:
        listener.close()
        if sensors is not None:
            stop_process(sensors)
        stop_process(node)
    log = (tmp_path / "policy.log").read_text()
    # One worker plans at a time and logs its chunk before the next starts, so the log's order is
    # the planning order: once odom was found stale, no chunk was planned any more.
    after = log[log.index(STALE):]
    assert not re.search(r"chunk \d+ at t=", after), "chunks kept coming on stale odometry:\n" + after
    assert re.search(r"chunk \d+ at t=", log[: log.index(STALE)]), log  # while odom was fresh, there were


def test_a_missing_checkpoint_stops_the_node_with_the_reason(ros_env: dict[str, str], tmp_path: Path) -> None:
    missing = tmp_path / "no_such_checkpoint"
    proc = subprocess.run([executable("policy_node"), "--ros-args", "-p", f"checkpoint:={missing}"], env=ros_env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "fatal" in proc.stderr and str(missing) in proc.stderr and "does not exist" in proc.stderr, proc.stderr
    proc = subprocess.run([executable("policy_node")], env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and "'checkpoint' is empty" in proc.stderr, proc.stderr
