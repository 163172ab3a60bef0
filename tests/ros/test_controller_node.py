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


def test_controller_node_modes_guard_and_sim_time(ros_env, ros_domain_id, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from geometry_msgs.msg import WrenchStamped
    from mof_msgs.msg import ActionChunk, ControllerStatus
    from nav_msgs.msg import Odometry
    from rclpy.parameter_client import AsyncParameterClient
    from rclpy.qos import QoSProfile
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    from mof_core import robot_model as rm
    from mof_core.action_space import ActionLayout
    from mof_core.control.config import DEFAULT_YAML, ControllerConfig
    from mof_ros import messages
    from tests.control.helpers import STATE_JOINTS, ee_poses, home_positions, pinocchio_model

    cmd = [executable("controller_node"), "--ros-args", "--params-file", "config/controller.yaml", "-p", "use_sim_time:=true"]
    logs = tmp_path / "logs"
    with processes(cmd, env=ros_env, log_dir=logs):
        wait_for_nodes(ros_domain_id, ["controller_node"], timeout=60)
        with RosProbe(ros_domain_id, "controller_probe") as probe:
            node, executor = probe.node, probe.executor
            qos = QoSProfile(depth=10)
            pub = {
                "clock": node.create_publisher(Clock, "/clock", qos),
                "joints": node.create_publisher(JointState, "/joint_states", qos),
                "odom": node.create_publisher(Odometry, "/odom", qos),
                "left": node.create_publisher(WrenchStamped, "/left_ee/wrench", qos),
                "right": node.create_publisher(WrenchStamped, "/right_ee/wrench", qos),
                "chunk": node.create_publisher(ActionChunk, "/mof/action_chunk", qos),
            }
            status: list[ControllerStatus] = []
            commands: list[JointState] = []
            node.create_subscription(ControllerStatus, "/wbc/status", status.append, qos)
            node.create_subscription(JointState, "/wbc/joint_command", commands.append, qos)
            reset = node.create_client(Trigger, "/wbc/reset_guard")
            state: dict[str, Any] = {"t": 100.0, "joints": True, "right_force": np.zeros(3)}
            joints = home_positions()

            def tick(n: int = 1) -> None:
                """Advance sim time by n × 10 ms, publishing the sensors at each step."""
                for _ in range(n):
                    state["t"] += 0.01
                    ns = round(state["t"] * 1e9)
                    clock = Clock()
                    clock.clock = messages.ns_to_stamp(ns)
                    pub["clock"].publish(clock)
                    if state["joints"]:
                        pub["joints"].publish(messages.joint_state_to_msg(STATE_JOINTS, joints, None, ns))
                    pub["odom"].publish(messages.odometry_to_msg(np.eye(4), np.zeros(3), np.zeros(3), ns))
                    pub["left"].publish(messages.wrench_to_msg(np.zeros(3), np.zeros(3), ns, "left_ee"))
                    pub["right"].publish(messages.wrench_to_msg(state["right_force"], np.zeros(3), ns, "right_ee"))
                    end = time.monotonic() + 0.01
                    while time.monotonic() < end:
                        executor.spin_once(timeout_sec=0.002)

            def wait_for(mode: str, seconds: float = 15.0) -> ControllerStatus:
                deadline = time.monotonic() + seconds
                while time.monotonic() < deadline:
                    tick()
                    if status and status[-1].mode == mode:
                        return status[-1]
                last = status[-1] if status else None
                raise AssertionError(f"no {mode!r} status; last: {last}\n{read_logs(logs)}")

            idle = wait_for("idle", 30.0)
            assert "no action chunk" in idle.reason and idle.chunk_age == -1.0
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
            tick(10)
            assert not commands  # no gripper command to hold before the first chunk: nothing sent
            # The node runs on the sim clock this test publishes (t = 100 s), not on wall time.
            stamp = idle.header.stamp.sec + idle.header.stamp.nanosec * 1e-9
            assert 100.0 < stamp <= state["t"] + 1e-6

            layout = ActionLayout.bimanual()
            left, right = ee_poses(pinocchio_model(), joints)
            actions = np.zeros((16, layout.dim))
            for side, T in (("left", left), ("right", right)):
                arm = layout.arm(side)
                actions[:, arm.position] = T[:3, 3] + np.outer(np.arange(16) * 0.004, [1.0, 0.0, 0.0])
                actions[:, arm.rot_col1], actions[:, arm.rot_col2] = T[:3, 0], T[:3, 1]
                actions[:, arm.gripper.start] = 0.5
            chunk = messages.action_chunk_to_msg(actions, layout.channel_names, 0.2, round(state["t"] * 1e9))
            pub["chunk"].publish(chunk)
            tracking = wait_for("tracking")
            assert tracking.reason == "" and 0.0 <= tracking.chunk_age < 5.0
            tick(20)
            last = commands[-1]
            assert list(last.name) == list(rm.COMMAND_JOINTS)
            assert len(last.velocity) == len(last.position) == len(rm.COMMAND_JOINTS)
            assert max(abs(v) for v in last.velocity) > 1e-4  # the hands are moving
            assert last.position[-2:] == pytest.approx([0.5, 0.5], abs=1e-3)

            state["right_force"] = np.array([0.0, 0.0, 130.0])
            latched = wait_for("latched")
            assert latched.guard_latched and latched.guard_side == "right"
            assert latched.guard_wrench.force.z == pytest.approx(130.0)
            state["right_force"] = np.zeros(3)
            tick(20)
            assert status[-1].mode == "latched" and not any(commands[-1].velocity)
            assert reset.wait_for_service(timeout_sec=10.0)
            future = reset.call_async(Trigger.Request())
            deadline = time.monotonic() + 10.0
            while not future.done() and time.monotonic() < deadline:
                tick()
            assert future.done() and future.result().success
            wait_for("tracking")

            bad = ActionChunk()
            bad.header.stamp = messages.ns_to_stamp(round(state["t"] * 1e9))
            bad.header.frame_id = "base"
            bad.dt, bad.horizon, bad.action_dim = 0.2, 16, layout.dim
            bad.channel_names = list(layout.channel_names)
            bad.actions = [float("nan")] * (16 * layout.dim)
            pub["chunk"].publish(bad)
            holding = wait_for("holding")
            assert "chunk refused" in holding.reason and "non-finite" in holding.reason
            tick(5)
            assert not any(commands[-1].velocity)

            # A valid chunk clears it; then stale joint states hold again.
            chunk = messages.action_chunk_to_msg(actions, layout.channel_names, 0.2, round(state["t"] * 1e9))
            pub["chunk"].publish(chunk)
            wait_for("tracking")
            state["joints"] = False
            holding = wait_for("holding")
            assert "joint states are" in holding.reason

            # A simulator reset rewinds /clock: the node forgets its histories, goes idle, sends
            # no command until a new chunk arrives, and tracks the new episode's chunks.
            state["joints"] = True
            state["t"] = 10.0
            idle = wait_for("idle")
            assert 10.0 < idle.header.stamp.sec + idle.header.stamp.nanosec * 1e-9 < 20.0
            assert any("clock jumped back" in s.reason for s in status[-50:])
            sent = len(commands)
            tick(10)
            assert len(commands) == sent
            pub["chunk"].publish(messages.action_chunk_to_msg(actions, layout.channel_names, 0.2, round(state["t"] * 1e9)))
            wait_for("tracking")
    assert "Traceback" not in read_logs(logs)


def test_controller_node_refuses_a_bad_parameter(ros_env) -> None:  # type: ignore[no-untyped-def]
    proc = subprocess.run(
        [executable("controller_node"), "--ros-args", "-p", "guard.force_limit_n:=-5.0"],
        env=ros_env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 1
    assert "guard.force_limit_n" in proc.stdout + proc.stderr


def test_a_huge_chunk_is_refused_without_stalling_the_control_timer(ros_env, ros_domain_id, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A 40 MB ActionChunk (10 M float32 actions) arrives while the node tracks: it is refused by
    its size before any conversion, and the 100 Hz timer keeps publishing, counted in the sim time
    of the commands' stamps, against a 1 s window just before it in the same run (on a loaded
    machine the node misses cycles anyway): over the 1 s of /clock after the chunk, the largest gap
    between commands exceeds the baseline's by at most 0.5 s and at least a quarter as many
    commands go out. What remains is the transport: receiving 48 MB over loopback DDS on two loaded cores
    takes a few hundred ms of the machine before any callback runs."""
    import array

    from geometry_msgs.msg import WrenchStamped
    from mof_msgs.msg import ActionChunk, ControllerStatus
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from mof_core.action_space import ActionLayout
    from mof_ros import messages
    from tests.control.helpers import STATE_JOINTS, ee_poses, home_positions, pinocchio_model

    cmd = [executable("controller_node"), "--ros-args", "--params-file", "config/controller.yaml", "-p", "use_sim_time:=true"]
    logs = tmp_path / "logs"
    with processes(cmd, env=ros_env, log_dir=logs):
        wait_for_nodes(ros_domain_id, ["controller_node"], timeout=60)
        with RosProbe(ros_domain_id, "controller_probe") as probe:
            node, executor = probe.node, probe.executor
            qos = QoSProfile(depth=10)
            pub = {
                "clock": node.create_publisher(Clock, "/clock", qos),
                "joints": node.create_publisher(JointState, "/joint_states", qos),
                "odom": node.create_publisher(Odometry, "/odom", qos),
                "left": node.create_publisher(WrenchStamped, "/left_ee/wrench", qos),
                "right": node.create_publisher(WrenchStamped, "/right_ee/wrench", qos),
                "chunk": node.create_publisher(ActionChunk, "/mof/action_chunk", qos),
            }
            status: list[ControllerStatus] = []
            stamps: list[float] = []
            node.create_subscription(ControllerStatus, "/wbc/status", status.append, qos)
            node.create_subscription(
                JointState, "/wbc/joint_command",
                lambda m: stamps.append(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9), qos,
            )  # fmt: skip
            joints = home_positions()
            t = [200.0]

            def tick() -> None:
                t[0] += 0.01
                ns = round(t[0] * 1e9)
                clock = Clock()
                clock.clock = messages.ns_to_stamp(ns)
                pub["clock"].publish(clock)
                pub["joints"].publish(messages.joint_state_to_msg(STATE_JOINTS, joints, None, ns))
                pub["odom"].publish(messages.odometry_to_msg(np.eye(4), np.zeros(3), np.zeros(3), ns))
                pub["left"].publish(messages.wrench_to_msg(np.zeros(3), np.zeros(3), ns, "left_ee"))
                pub["right"].publish(messages.wrench_to_msg(np.zeros(3), np.zeros(3), ns, "right_ee"))
                end = time.monotonic() + 0.01
                while time.monotonic() < end:
                    executor.spin_once(timeout_sec=0.002)

            def wait_for(mode: str, seconds: float = 30.0) -> ControllerStatus:
                deadline = time.monotonic() + seconds
                while time.monotonic() < deadline:
                    tick()
                    if status and status[-1].mode == mode:
                        return status[-1]
                raise AssertionError(f"no {mode!r} status; last: {status[-1] if status else None}\n{read_logs(logs)}")

            wait_for("idle")
            layout = ActionLayout.bimanual()
            left, right = ee_poses(pinocchio_model(), joints)
            actions = np.zeros((16, layout.dim))
            for side, T in (("left", left), ("right", right)):
                arm = layout.arm(side)
                actions[:, arm.position] = T[:3, 3]
                actions[:, arm.rot_col1], actions[:, arm.rot_col2] = T[:3, 0], T[:3, 1]
            pub["chunk"].publish(messages.action_chunk_to_msg(actions, layout.channel_names, 0.2, round(t[0] * 1e9)))
            wait_for("tracking")

            def window_after(start: float) -> tuple[float, int]:
                """(largest gap, count) of the command stamps in (start, now], the gaps from start
                and to now included (a node still stalled at the end has a gap there)."""
                window = [s for s in stamps if start < s <= t[0] + 1e-6]
                return float(np.diff([start, *window, t[0]]).max()), len(window)

            start = t[0]
            for _ in range(100):
                tick()
            base_gap, base_count = window_after(start)

            huge = ActionChunk()
            huge.header.stamp = messages.ns_to_stamp(round(t[0] * 1e9))
            huge.header.frame_id = "base"
            huge.dt, huge.action_dim = 0.2, layout.dim
            huge.horizon = 10_000_000 // layout.dim  # consistent sizes, 40 MB of float32
            # A million channel names on top: 8 MB more to carry, but a million Python strings to
            # build when the message is deserialized, which the fixed node never does.
            huge.channel_names = ["x"] * 1_000_000
            values = array.array("f")
            values.frombytes(np.zeros(huge.horizon * layout.dim, dtype=np.float32).tobytes())
            huge.actions = values
            pub["chunk"].publish(huge)
            start = t[0]
            for _ in range(100):
                tick()
            gap, count = window_after(start)
            figures = f"largest command gap {gap:.3f} s ({base_gap:.3f} s before), {count} commands ({base_count} before)"
            assert gap <= base_gap + 0.5 + 1e-6, figures
            # the count is the weaker sign (a loaded machine also drops cycles while 48 MB cross
            # loopback: 14 of 40 seen in a CI run with a 0.41 s largest gap); a stalled timer shows
            # as the gap above
            assert count >= 0.25 * base_count, figures
            refused = [s for s in status if "chunk refused" in s.reason]
            assert refused and "too large" in refused[-1].reason, [s.reason for s in status[-3:]]
    assert "Traceback" not in read_logs(logs)
