"""controller_node in its own process, on sim time that this test drives through /clock: every
ControllerConfig field is a node parameter with the YAML value; it idles
without a chunk, tracks an ActionChunk, latches the wrench guard and releases it on
/wbc/reset_guard, holds on a NaN chunk and on stale joint states, starts afresh when /clock jumps
back (a simulator reset), and refuses a bad parameter."""

from __future__ import annotations

import subprocess
import time
from typing import Any

import numpy as np
import pytest

from tests.ros.rosutil import RosProbe, executable, processes, read_logs, wait_for_nodes

pytestmark = pytest.mark.ros

CONTROLLER_CMD = ["--ros-args", "--params-file", "config/controller.yaml", "-p", "use_sim_time:=true"]


class SensorBench:
    """The robot's side of controller_node's topics, on a sim clock this test owns: each `tick`
    advances /clock by 10 ms and publishes joint states (unless ``joints_live`` is off), odometry
    and both wrenches stamped at it; /wbc/status and /wbc/joint_command are collected."""

    def __init__(self, probe: RosProbe, logs: Any, t0: float) -> None:
        from geometry_msgs.msg import WrenchStamped
        from mof_msgs.msg import ActionChunk, ControllerStatus
        from nav_msgs.msg import Odometry
        from rclpy.qos import QoSProfile
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState

        from tests.control.helpers import home_positions

        self.node, self.executor, self.logs = probe.node, probe.executor, logs
        qos = QoSProfile(depth=10)
        self.pub = {
            "clock": self.node.create_publisher(Clock, "/clock", qos),
            "joints": self.node.create_publisher(JointState, "/joint_states", qos),
            "odom": self.node.create_publisher(Odometry, "/odom", qos),
            "left": self.node.create_publisher(WrenchStamped, "/left_ee/wrench", qos),
            "right": self.node.create_publisher(WrenchStamped, "/right_ee/wrench", qos),
            "chunk": self.node.create_publisher(ActionChunk, "/mof/action_chunk", qos),
        }
        self.status: list[Any] = []
        self.commands: list[Any] = []
        self.node.create_subscription(ControllerStatus, "/wbc/status", self.status.append, qos)
        self.node.create_subscription(JointState, "/wbc/joint_command", self.commands.append, qos)
        self.t = t0
        self.joints = home_positions()
        self.joints_live = True
        self.right_force = np.zeros(3)

    @property
    def ns(self) -> int:
        return round(self.t * 1e9)

    def tick(self, n: int = 1) -> None:
        """Advance sim time by n × 10 ms, publishing the sensors at each step."""
        from rosgraph_msgs.msg import Clock

        from mof_ros import messages
        from tests.control.helpers import STATE_JOINTS

        for _ in range(n):
            self.t += 0.01
            clock = Clock()
            clock.clock = messages.ns_to_stamp(self.ns)
            self.pub["clock"].publish(clock)
            if self.joints_live:
                self.pub["joints"].publish(
                    messages.joint_state_to_msg(STATE_JOINTS, self.joints, None, self.ns)
                )
            self.pub["odom"].publish(messages.odometry_to_msg(np.eye(4), np.zeros(3), np.zeros(3), self.ns))
            self.pub["left"].publish(messages.wrench_to_msg(np.zeros(3), np.zeros(3), self.ns, "left_ee"))
            self.pub["right"].publish(
                messages.wrench_to_msg(self.right_force, np.zeros(3), self.ns, "right_ee")
            )
            end = time.monotonic() + 0.01
            while time.monotonic() < end:
                self.executor.spin_once(timeout_sec=0.002)

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.005)

    def clock_only(self) -> None:
        """Advance sim time by 10 ms publishing /clock only (no sensor reading at it)."""
        from rosgraph_msgs.msg import Clock

        from mof_ros import messages

        self.t += 0.01
        clock = Clock()
        clock.clock = messages.ns_to_stamp(self.ns)
        self.pub["clock"].publish(clock)
        self.spin(0.3)

    def send(self, t: float, *streams: str) -> None:
        """Publish the readings of ``streams`` (``joints``, ``odom``, ``left``, ``right``) stamped ``t``."""
        from mof_ros import messages
        from tests.control.helpers import STATE_JOINTS

        ns = round(t * 1e9)
        make = {
            "joints": lambda: messages.joint_state_to_msg(STATE_JOINTS, self.joints, None, ns),
            "odom": lambda: messages.odometry_to_msg(np.eye(4), np.zeros(3), np.zeros(3), ns),
            "left": lambda: messages.wrench_to_msg(np.zeros(3), np.zeros(3), ns, "left_ee"),
            "right": lambda: messages.wrench_to_msg(self.right_force, np.zeros(3), ns, "right_ee"),
        }
        for stream in streams:
            self.pub[stream].publish(make[stream]())
        self.spin(0.3)

    def chunk_at(self, t: float) -> Any:
        saved, self.t = self.t, t
        try:
            return self.home_chunk()
        finally:
            self.t = saved

    def matched(self, *publishers: str, seconds: float = 30.0) -> None:
        """Until each of ``publishers`` has a subscriber (controller_node's)."""
        deadline = time.monotonic() + seconds
        while any(self.pub[p].get_subscription_count() == 0 for p in publishers):
            assert time.monotonic() < deadline, f"no subscriber for {publishers}"
            self.spin(0.05)

    def log_shows(self, text: str, seconds: float = 10.0) -> bool:
        """Whether the node's log shows ``text`` within ``seconds`` (spinning meanwhile)."""
        deadline = time.monotonic() + seconds
        while text not in read_logs(self.logs):
            if time.monotonic() > deadline:
                return False
            self.spin(0.05)
        return True

    def wait_for(self, mode: str, reason: str = "", seconds: float = 30.0) -> Any:
        """Tick until the latest status is in ``mode`` with ``reason`` in its reason. On a loaded
        machine a message can reach the node late, so another input's timeout may be the first
        reason it gives (a CI run saw "odometry is 0.210 s old" before "joint states are ..."):
        the property is the reason it settles on, not the first one."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.tick()
            if self.status and self.status[-1].mode == mode and reason in self.status[-1].reason:
                return self.status[-1]
        last = self.status[-1] if self.status else None
        raise AssertionError(f"no {mode!r} status with {reason!r}; last: {last}\n{read_logs(self.logs)}")

    def home_chunk(self, drift_x_per_step: float = 0.0) -> Any:
        """An ActionChunk from the home hand poses (drifting in x by ``drift_x_per_step``), grippers 0.5."""
        from mof_core.action_space import ActionLayout
        from mof_core.control.chunk import ActionChunkData
        from mof_ros import messages
        from tests.control.helpers import ee_poses, pinocchio_model

        layout = ActionLayout.bimanual()
        left, right = ee_poses(pinocchio_model(), self.joints)
        actions = np.zeros((16, layout.dim))
        for side, T in (("left", left), ("right", right)):
            arm = layout.arm(side)
            actions[:, arm.position] = T[:3, 3] + np.outer(np.arange(16) * drift_x_per_step, [1.0, 0.0, 0.0])
            actions[:, arm.rot_col1], actions[:, arm.rot_col2] = T[:3, 0], T[:3, 1]
            actions[:, arm.gripper.start] = 0.5
        return messages.action_chunk_to_msg(ActionChunkData(self.ns, 0.2, actions, layout.channel_names))


def test_controller_node_modes_guard_and_sim_time(ros_env, ros_domain_id, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from mof_msgs.msg import ActionChunk
    from rclpy.parameter_client import AsyncParameterClient
    from std_srvs.srv import Trigger

    from mof_core import robot_model as rm
    from mof_core.action_space import ActionLayout
    from mof_core.control.config import DEFAULT_YAML, ControllerConfig
    from mof_ros import messages

    logs = tmp_path / "logs"
    with processes([executable("controller_node"), *CONTROLLER_CMD], env=ros_env, log_dir=logs):
        wait_for_nodes(ros_domain_id, ["controller_node"], timeout=60)
        with RosProbe(ros_domain_id, "controller_probe") as probe:
            bench = SensorBench(probe, logs, t0=100.0)
            node, executor, status, commands = probe.node, probe.executor, bench.status, bench.commands
            reset = node.create_client(Trigger, "/wbc/reset_guard")

            idle = bench.wait_for("idle", "no action chunk")
            assert idle.chunk_age == -1.0
            # Every field of ControllerConfig is a parameter of the node, with the YAML's value.
            params = AsyncParameterClient(node, "controller_node")
            assert params.wait_for_services(timeout_sec=10.0)
            future = params.list_parameters()
            executor.spin_until_future_complete(future, timeout_sec=10.0)
            names = set(future.result().result.names)
            expected = ControllerConfig.from_yaml(DEFAULT_YAML).to_flat()
            assert set(expected) <= names, sorted(set(expected) - names)
            future = params.get_parameters(["guard.force_limit_n", "admittance.stiffness_translational"])
            executor.spin_until_future_complete(future, timeout_sec=10.0)
            values = future.result().values
            assert values[0].double_value == 120.0
            assert list(values[1].double_array_value) == [300.0, 300.0, 300.0]
            bench.tick(10)
            assert not commands  # no gripper command to hold before the first chunk: nothing sent
            # The node runs on the sim clock this test publishes (t = 100 s), not on wall time.
            stamp = idle.header.stamp.sec + idle.header.stamp.nanosec * 1e-9
            assert 100.0 < stamp <= bench.t + 1e-6

            bench.pub["chunk"].publish(bench.home_chunk(drift_x_per_step=0.004))
            tracking = bench.wait_for("tracking")
            assert tracking.reason == "" and 0.0 <= tracking.chunk_age < 5.0
            bench.tick(20)
            last = commands[-1]
            assert list(last.name) == list(rm.COMMAND_JOINTS)
            assert len(last.velocity) == len(last.position) == len(rm.COMMAND_JOINTS)
            assert max(abs(v) for v in last.velocity) > 1e-4  # the hands are moving
            assert last.position[-2:] == pytest.approx([0.5, 0.5], abs=1e-3)

            bench.right_force = np.array([0.0, 0.0, 130.0])
            latched = bench.wait_for("latched")
            assert latched.guard_latched and latched.guard_side == "right"
            assert latched.guard_wrench.force.z == pytest.approx(130.0)
            bench.right_force = np.zeros(3)
            bench.tick(20)
            assert status[-1].mode == "latched" and not any(commands[-1].velocity)
            assert reset.wait_for_service(timeout_sec=10.0)
            future = reset.call_async(Trigger.Request())
            deadline = time.monotonic() + 10.0
            while not future.done() and time.monotonic() < deadline:
                bench.tick()
            assert future.done() and future.result().success
            bench.wait_for("tracking")

            layout = ActionLayout.bimanual()
            bad = ActionChunk()
            bad.header.stamp = messages.ns_to_stamp(bench.ns)
            bad.header.frame_id = "base"
            bad.dt, bad.horizon, bad.action_dim = 0.2, 16, layout.dim
            bad.channel_names = list(layout.channel_names)
            bad.actions = [float("nan")] * (16 * layout.dim)
            bench.pub["chunk"].publish(bad)
            bench.wait_for("holding", "non-finite")
            assert "chunk refused" in status[-1].reason
            bench.tick(5)
            assert not any(commands[-1].velocity)

            # A valid chunk clears it; then stale joint states hold again.
            bench.pub["chunk"].publish(bench.home_chunk(drift_x_per_step=0.004))
            bench.wait_for("tracking")
            bench.joints_live = False
            bench.wait_for("holding", "joint states are")

            # A simulator reset rewinds /clock: the node forgets its histories, goes idle, sends
            # no command until a new chunk arrives, and tracks the new episode's chunks.
            bench.joints_live = True
            bench.t = 10.0
            idle = bench.wait_for("idle")
            assert 10.0 < idle.header.stamp.sec + idle.header.stamp.nanosec * 1e-9 < 20.0
            assert any("clock jumped back" in s.reason for s in status[-50:])
            sent = len(commands)
            bench.tick(10)
            assert len(commands) == sent
            bench.pub["chunk"].publish(bench.home_chunk(drift_x_per_step=0.004))
            bench.wait_for("tracking")
    assert "Traceback" not in read_logs(logs)


def test_a_chunk_before_the_first_clock_is_judged_once_the_clock_runs(ros_env, ros_domain_id, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`mof sim` starting: the policy, which already has the simulator's /clock, plans its first
    chunk (stamped 0.54) before controller_node has had any /clock, so the node's sim clock reads
    0. It was refused, "chunk stamped 0.540 s in the future", and the robot held until the next
    chunk, a replan period later; the node's first cycle on the running clock judges it now."""
    logs = tmp_path / "logs"
    with processes([executable("controller_node"), *CONTROLLER_CMD], env=ros_env, log_dir=logs):
        wait_for_nodes(ros_domain_id, ["controller_node"], timeout=60)
        with RosProbe(ros_domain_id, "controller_probe") as probe:
            bench = SensorBench(probe, logs, t0=0.54)
            bench.matched("chunk")
            bench.pub["chunk"].publish(bench.home_chunk())  # no /clock yet
            bench.spin(1.0)
            bench.t = 0.50  # the simulator's first tick after its boot settling
            bench.wait_for("tracking")
    text = read_logs(logs)
    assert "action chunk refused" not in text and "in the future" not in text, text
    assert "Traceback" not in text


def test_after_a_clock_rewind_the_new_episode_is_tracked_and_old_messages_are_dropped_quietly(  # type: ignore[no-untyped-def]
        ros_env, ros_domain_id, tmp_path) -> None:
    """A simulator reset rewinds /clock (from ~10.1 s to 1.0 s here), and two kinds of message
    cross it. The new episode's first chunk can be handled after the clock went back but before
    the cycle that noticed it: it was refused "out-of-order chunk: stamp 1.000 is not newer than
    the last accepted 10.0…", and the robot held for a replan period. Messages sent before the
    reset and delivered after it are stamped on the old clock: the policy's last chunk was refused
    "chunk stamped 9.1 s in the future", and a wrench or joint state held the robot for a cycle
    with a WARN ("joint states are stamped 9.1 s in the future"). Now the chunk is tracked and the
    leftovers are dropped with a DEBUG line; a future stamp outside a reset is still refused and
    logged."""
    logs = tmp_path / "logs"
    debug = [*CONTROLLER_CMD, "--log-level", "controller_node:=debug"]
    with processes([executable("controller_node"), *debug], env=ros_env, log_dir=logs):
        wait_for_nodes(ros_domain_id, ["controller_node"], timeout=60)
        with RosProbe(ros_domain_id, "controller_probe") as probe:
            bench = SensorBench(probe, logs, t0=10.0)
            bench.wait_for("idle", "no action chunk")
            bench.pub["chunk"].publish(bench.home_chunk())
            bench.wait_for("tracking")
            bench.tick(10)
            old = bench.t
            # the reset: /clock and the new episode's first odometry at 1.00, then the policy's last
            # chunk of the old episode (still in flight) and its first of the new one, before the
            # node's next cycle (due one period after the jump)
            bench.t = 0.99
            bench.clock_only()
            bench.send(bench.t, "odom")
            bench.pub["chunk"].publish(bench.chunk_at(old + 0.01))
            bench.pub["chunk"].publish(bench.home_chunk())
            bench.spin(0.5)
            bench.clock_only()  # 1.01: a cycle
            # readings sent before the reset, delivered after the cycle went back, before any new one
            bench.send(old + 0.01, "joints", "left", "right")
            bench.clock_only()  # 1.02: a cycle with no new reading of them
            bench.wait_for("tracking")
            text = read_logs(logs)
            assert "action chunk refused" not in text and "in the future" not in text, text
            for source in ("chunk", "joint_states", "left_wrench", "right_wrench"):
                assert f"dropped {source} stamped {old + 0.01:.3f} s" in text, text
            # outside a reset a future stamp is refused and logged as ever
            bench.tick(60)
            bench.pub["chunk"].publish(bench.chunk_at(bench.t + 3.0))
            assert bench.log_shows("action chunk refused: chunk stamped 3.000 s in the future"), read_logs(logs)
            bench.send(bench.t + 3.0, "right")
            bench.clock_only()
            assert bench.log_shows("holding: right wrench is stamped 2.990 s in the future"), read_logs(logs)
    assert "Traceback" not in read_logs(logs)


def test_controller_node_refuses_a_bad_parameter(ros_env) -> None:  # type: ignore[no-untyped-def]
    proc = subprocess.run(
        [executable("controller_node"), "--ros-args", "-p", "guard.force_limit_n:=-5.0"],
        env=ros_env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 1
    assert "guard.force_limit_n" in proc.stdout + proc.stderr


def test_realtime_priority_puts_the_control_thread_under_fifo_or_logs_why(ros_env, ros_domain_id, tmp_path) -> None:  # type: ignore[no-untyped-def]
    import os

    logs = tmp_path / "logs"
    with processes([executable("controller_node"), *CONTROLLER_CMD, "-p", "realtime_priority:=10"], env=ros_env,
                   log_dir=logs) as procs:
        wait_for_nodes(ros_domain_id, ["controller_node"], timeout=60)  # it answers the graph under FIFO too
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and "realtime_priority: " not in read_logs(logs) \
                and "control thread under" not in read_logs(logs):
            time.sleep(0.2)
        text = read_logs(logs)
        pid = procs[0].pid
        tasks = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        policies = {t: os.sched_getscheduler(t) for t in tasks}
        if "control thread under SCHED_FIFO priority 10" in text:
            assert policies[pid] == os.SCHED_FIFO and os.sched_getparam(pid).sched_priority == 10, text
            # DDS's threads, started before the request, keep normal scheduling
            assert any(p == os.SCHED_OTHER for t, p in policies.items() if t != pid), policies
        else:
            assert "realtime_priority: SCHED_FIFO not permitted at priority 10" in text, text
            assert policies[pid] == os.SCHED_OTHER


def test_a_huge_chunk_is_refused_without_stalling_the_control_timer(ros_env, ros_domain_id, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A 40 MB ActionChunk (10 M float32 actions) arrives while the node tracks: it is refused by
    its size before any conversion, and the 100 Hz timer keeps publishing, counted in the sim time
    of the commands' stamps, against a 1 s window just before it in the same run (on a loaded
    machine the node misses cycles anyway): from the chunk's publication to 0.5 s of /clock after
    its refusal, the largest gap between commands exceeds the baseline's by at most 0.5 s and at
    least a quarter as many commands per tick go out. What remains is the transport: receiving
    48 MB over loopback DDS on two loaded cores takes a few hundred ms of the machine before any
    callback runs."""
    import array

    from mof_msgs.msg import ActionChunk

    from mof_core.action_space import ActionLayout
    from mof_ros import messages

    logs = tmp_path / "logs"
    with processes([executable("controller_node"), *CONTROLLER_CMD], env=ros_env, log_dir=logs):
        wait_for_nodes(ros_domain_id, ["controller_node"], timeout=60)
        with RosProbe(ros_domain_id, "controller_probe") as probe:
            bench = SensorBench(probe, logs, t0=200.0)
            tick = bench.tick
            bench.wait_for("idle")
            layout = ActionLayout.bimanual()
            bench.pub["chunk"].publish(bench.home_chunk())
            bench.wait_for("tracking")

            def window_after(start: float) -> tuple[float, int]:
                """(largest gap, count) of the command stamps in (start, now], the gaps from start
                and to now included (a node still stalled at the end has a gap there)."""
                stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in bench.commands]
                window = [s for s in stamps if start < s <= bench.t + 1e-6]
                return float(np.diff([start, *window, bench.t]).max()), len(window)

            start = bench.t
            tick(100)
            base_gap, base_count = window_after(start)

            huge = ActionChunk()
            huge.header.stamp = messages.ns_to_stamp(bench.ns)
            huge.header.frame_id = "base"
            huge.dt, huge.action_dim = 0.2, layout.dim
            huge.horizon = 10_000_000 // layout.dim  # consistent sizes, 40 MB of float32
            # A million channel names on top: 8 MB more to carry, but a million Python strings to
            # build when the message is deserialized, which the fixed node never does.
            huge.channel_names = ["x"] * 1_000_000
            values = array.array("f")
            values.frombytes(np.zeros(huge.horizon * layout.dim, dtype=np.float32).tobytes())
            huge.actions = values
            bench.pub["chunk"].publish(huge)
            start = bench.t
            # the refusal is reported when the 48 MB have crossed loopback, which on a loaded
            # machine can take longer than the baseline's second (a CI run saw none within it):
            # the window runs from the publication to 0.5 s of /clock after the refusal
            refused = bench.wait_for("holding", "too large", seconds=120.0)
            tick(50)
            gap, count = window_after(start)
            ticks = round((bench.t - start) / 0.01)
            figures = (f"largest command gap {gap:.3f} s ({base_gap:.3f} s before), {count} commands in {ticks} "
                       f"ticks ({base_count} in 100 before)")  # fmt: skip
            assert gap <= base_gap + 0.5 + 1e-6, figures
            # the count is the weaker sign (a loaded machine also drops cycles while 48 MB cross
            # loopback: 14 of 40 seen in a CI run with a 0.41 s largest gap); a stalled timer shows
            # as the gap above
            assert count >= 0.25 * base_count * ticks / 100, figures
            assert "chunk refused" in refused.reason, refused.reason
    assert "Traceback" not in read_logs(logs)
