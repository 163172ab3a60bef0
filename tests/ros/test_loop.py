"""The whole loop, three node processes on sim time: sim_bridge_node → policy_node → controller_node,
with the scripted policy (policy_node ``-p policy:=scripted``, the task's demonstrator planning
from the live state as a learned policy would) and the real guard limits of config/controller.yaml.

1. Chunks flow (one per replan period of sim time, stamped at the newest observation, the router
   topic silent for a script), the controller tracks them without a guard latch; then the policy
   node is killed (SIGKILL, as a crash) and the controller goes on with its last chunk until the
   chunk timeout (sim time), then holds: zero joint velocities and mode ``holding``.
2. ``mof sim --task lift_tray --policy scripted --episodes 1``: the task succeeds through the
   three real processes, with no guard latch.

The learned policy's chunks and router weights through a real node: tests/ros/test_policy_node.py.
Everything is counted in sim time; wall-clock bounds are liveness timeouts only.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mof_ros import messages as m
from mof_ros import stack
from sim_bridge.tasks import controller_overrides, make_task
from tests.ros.rosutil import REPO_ROOT, RosProbe, processes, read_logs

pytestmark = pytest.mark.ros
REPLAN = 1.6
#: the controller's chunk timeout for this test (s of sim time; config/controller.yaml says 5).
CHUNK_TIMEOUT = 3.0
S = 1e9


class LoopProbe:
    """Subscribes, on sim time, to what the loop publishes."""

    def __init__(self, domain_id: int) -> None:
        from mof_msgs.msg import ActionChunk, ControllerStatus, RouterWeights
        from sensor_msgs.msg import JointState

        self.ros = RosProbe(domain_id, "mof_test_loop_probe", sim_time=True)
        self.node = self.ros.node
        self.lock = threading.Lock()
        self.chunks: list[m.ActionChunkData] = []
        self.weights: list[m.RouterWeightsData] = []
        self.status: list[tuple[float, str, str, float, float]] = []
        self.commands: list[tuple[float, np.ndarray]] = []
        sub = self.node.create_subscription
        sub(ActionChunk, "/mof/action_chunk", lambda msg: self._add(self.chunks, m.action_chunk_from_msg(msg)), 10)
        sub(RouterWeights, "/mof/router_weights", lambda msg: self._add(self.weights, m.router_weights_from_msg(msg)), 10)
        sub(ControllerStatus, "/wbc/status", self._on_status, 50)
        sub(JointState, "/wbc/joint_command", self._on_command, 50)
        self.ros.spin_in_background()

    def _add(self, where: list, item: object) -> None:
        with self.lock:
            where.append(item)

    def _on_status(self, msg) -> None:  # type: ignore[no-untyped-def]
        self._add(self.status, (m.stamp_to_ns(msg.header.stamp) / S, msg.mode, msg.reason,
                                msg.left_position_error, msg.right_position_error))

    def _on_command(self, msg) -> None:  # type: ignore[no-untyped-def]
        self._add(self.commands, (self.now(), np.asarray(msg.velocity, dtype=float)))

    def now(self) -> float:
        return self.node.get_clock().now().nanoseconds / S

    def wait(self, what: str, condition, timeout: float, procs) -> None:  # type: ignore[no-untyped-def]
        deadline = time.monotonic() + timeout
        while not condition():
            for p in procs:
                assert p.poll() is None, f"{p.args[0]} exited with {p.returncode} while waiting for {what}"
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.1)

    def close(self) -> None:
        self.ros.close()


def test_three_processes_close_the_loop_and_a_dead_policy_leaves_the_controller_holding(
    ros_env: dict[str, str], ros_domain_id: int, tmp_path: Path
) -> None:
    # the stack's own command lines (mof_ros.stack: parameter files, sim time); the real guard limits
    sim = [*stack.node("sim_bridge_node").executable(), *stack.node("sim_bridge_node").ros_args(sim=True),
           "-p", "task:=lift_tray", "-p", "low_dim:=true"]
    controller = [*stack.node("controller_node").executable(), *stack.node("controller_node").ros_args(sim=True),
                  "-p", f"scheduler.chunk_timeout_s:={CHUNK_TIMEOUT}",
                  # what lift_tray sets on the controller (fixed base: upper body only), as `mof sim` runs it
                  *stack.parameter_args(controller_overrides(make_task("lift_tray")))]
    policy = [*stack.node("policy_node").executable(), *stack.node("policy_node").ros_args(sim=True),
              "-p", "policy:=scripted", "-p", "task:=lift_tray", "-p", f"replan_period:={REPLAN}",
              "-p", "num_threads:=1"]
    probe = LoopProbe(ros_domain_id)
    try:
        with processes(sim, controller, policy, env=ros_env, log_dir=tmp_path / "logs") as procs:
            try:
                # --- the loop runs: chunks over 4 s of sim time (the reach and the descent; the
                # grippers close at ~5 s, where the open lift defect of the next test begins)
                probe.wait("3 chunks", lambda: len(probe.chunks) >= 3, 150.0, procs)
                t_first = probe.chunks[0].stamp_ns / S
                probe.wait("4 s of sim time", lambda: probe.now() > t_first + 4.0, 60.0, procs)
                with probe.lock:
                    chunks, weights = list(probe.chunks), list(probe.weights)
                    status = [s for s in probe.status if s[0] >= t_first]
                    commands = [c for c in probe.commands if c[0] >= t_first]

                # --- the policy node dies; the controller must hold once its chunk times out
                procs[2].send_signal(signal.SIGKILL)
                procs[2].wait(timeout=10)
                t_kill = probe.now()
                t_last_chunk = max(c.stamp_ns for c in probe.chunks) / S
                probe.wait("the chunk timeout", lambda: probe.now() > t_last_chunk + CHUNK_TIMEOUT + 1.0, 60.0,
                           procs[:2])
                with probe.lock:
                    after = [s for s in probe.status if s[0] > t_last_chunk + CHUNK_TIMEOUT + 0.3]
                    held = [v for t, v in probe.commands if t > t_last_chunk + CHUNK_TIMEOUT + 0.3]
            except AssertionError as exc:
                raise AssertionError(f"{exc}\n{read_logs(tmp_path / 'logs')}") from exc
    finally:
        probe.close()
    logs = read_logs(tmp_path / "logs")

    # chunks: one per replan period of sim time, horizon 16 at 0.2 s, the canonical 20-D layout
    assert all(c.horizon == 16 and c.action_dim == 20 and c.dt == 0.2 and c.frame_id == "base" for c in chunks)
    gaps = np.diff([c.stamp_ns / S for c in chunks])
    assert np.all(gaps >= REPLAN - 0.05), gaps
    # a script has no router: the router topic stays silent
    assert weights == []
    # the controller tracks: from its first chunk on it reports `tracking` and moves the joints
    first = next(i for i, s in enumerate(status) if s[1] == "tracking")
    status = status[first:]
    # (counted, not timed: anything but tracking must be a hold on an input that arrived late on
    # this shared machine — a timeout in sim time — never another fault)
    tracking = [s for s in status if s[1] == "tracking"]
    other = [s for s in status if s[1] != "tracking"]
    assert all(s[1] == "holding" and " s old " in s[2] for s in other), (sorted({(s[1], s[2]) for s in other})[:5], logs[-4000:])
    assert len(tracking) > 50, (len(tracking), len(status))
    errors = np.array([[s[3], s[4]] for s in tracking])
    assert np.all(np.isfinite(errors))
    # the low-passed targets start at the hands: the first tracking cycle is within a few cm (a
    # bypassed 1 Hz filter would put the error at the full target distance at once)
    assert errors[0].max() < 0.05, errors[:5]
    # the real guard never latched: the scripted motions touch nothing hard
    assert not any(s[1] == "latched" for s in probe.status), sorted({s[2] for s in probe.status if s[1] == "latched"})
    assert any(np.abs(v).max() > 1e-3 for _, v in commands)  # it moves the robot
    # after the policy died: the controller went on with its last chunk until the chunk timeout
    # (in sim time), then held with all joint velocities zero
    assert t_kill > t_last_chunk
    before = [s for s in probe.status if t_last_chunk + 0.2 < s[0] < t_last_chunk + CHUNK_TIMEOUT - 0.3]
    assert any(s[1] == "tracking" for s in before), sorted({(s[1], s[2]) for s in before})
    assert after and all(s[1] == "holding" for s in after), sorted({(s[1], s[2]) for s in after})
    assert held and all(np.abs(v).max() == 0.0 for v in held)


@pytest.mark.slow
def test_the_scripted_policy_solves_lift_tray_through_the_three_processes(ros_env: dict[str, str],
                                                                          tmp_path: Path) -> None:
    """``mof sim --task lift_tray --policy scripted --episodes 1``: success, no guard latch (real limits).

    It failed on a loaded machine until the simulator ran in lockstep with the controller (each
    command applied over its own control period, docs/sim.md; docs/loop.md, "Known limits")."""
    import json
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "mof_core.cli", "sim", "--task", "lift_tray", "--policy", "scripted",
                           "--episodes", "1", "--out", str(tmp_path / "run"), "--json"],
                          env=ros_env, cwd=REPO_ROOT, capture_output=True, text=True, timeout=900)
    logs = read_logs(tmp_path / "run" / "logs")
    assert proc.returncode == 0, proc.stderr + logs[-4000:]
    result = json.loads(proc.stdout)
    report = f"{json.dumps(result['per_episode'])}\n{proc.stderr}\n{logs[-6000:]}"
    assert (result["successes"], result["episodes"]) == (1, 1), report
    assert result["guard_latches"] == 0 and result["peak_wrist_force_n"] < 120.0, report
