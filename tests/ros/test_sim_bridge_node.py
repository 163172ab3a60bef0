"""sim_bridge_node in its own process: topics arrive in another process with the declared types
and roughly the declared rates, images are real renders, commands move the robot, bad commands
are refused (logged, not applied), and the reset / success services answer."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from tests.ros.rosutil import executable, processes, read_logs, wait_for_nodes

pytestmark = pytest.mark.ros


def _command(names, velocity, position):  # type: ignore[no-untyped-def]
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.name = list(names)
    msg.velocity = [float(v) for v in velocity]
    msg.position = [float(p) for p in position]
    return msg


def test_sim_bridge_node_topics_commands_services(ros_env, ros_domain_id, tmp_path) -> None:
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image, JointState
    from std_srvs.srv import Trigger

    from mof_core import robot_model as rm

    cmd = [executable("sim_bridge_node"), "--ros-args", "--params-file", "config/sim_bridge.yaml", "-p", "seed:=-1"]
    with processes(cmd, env=ros_env, log_dir=tmp_path / "logs"):
        wait_for_nodes(ros_domain_id, ["sim_bridge_node"], timeout=60)
        context = Context()
        rclpy.init(context=context, domain_id=ros_domain_id)
        try:
            node = rclpy.create_node("sim_bridge_probe", context=context)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            got: dict[str, list] = {}
            topics = {
                "/clock": Clock, "/joint_states": JointState, "/odom": Odometry,
                "/left_ee/wrench": WrenchStamped, "/right_ee/wrench": WrenchStamped,
                "/camera/head/image_raw": Image, "/camera/left_wrist/image_raw": Image,
                "/camera/right_wrist/image_raw": Image,
            }  # fmt: skip
            for topic, typ in topics.items():
                node.create_subscription(typ, topic, lambda m, t=topic: got.setdefault(t, []).append((time.monotonic(), m)), 10)
            cmd_pub = node.create_publisher(JointState, "/wbc/joint_command", 10)

            def spin_for(seconds: float) -> None:
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    executor.spin_once(timeout_sec=0.01)

            # Wait for the first messages on every topic, then measure rates over 3 s.
            deadline = time.monotonic() + 30
            while len(got) < len(topics) and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            assert set(got) == set(topics), f"missing topics {set(topics) - set(got)}\n{read_logs(tmp_path / 'logs')}"
            got.clear()
            spin_for(3.0)
            for topic, typ in topics.items():
                assert all(isinstance(m, typ) for _, m in got[topic]), topic
            rate = {t: len(v) / 3.0 for t, v in got.items()}
            # Declared: state topics 100 Hz, cameras 10 Hz; a 2-core machine shared with other
            # tests gets "roughly": at least a third of it.
            for t in ("/clock", "/joint_states", "/odom", "/left_ee/wrench", "/right_ee/wrench"):
                assert rate[t] >= 33.0, (t, rate)
            for t in [t for t in topics if t.startswith("/camera")]:
                assert 3.0 <= rate[t] <= 13.0, (t, rate)

            js = got["/joint_states"][-1][1]
            assert set(rm.ACTUATED_JOINTS + rm.WHEEL_JOINTS + rm.GRIPPER_JOINTS) <= set(js.name)
            assert len(js.position) == len(js.name) == len(js.velocity)
            odom = got["/odom"][-1][1]
            assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base")
            assert abs(math.hypot(odom.pose.pose.orientation.z, odom.pose.pose.orientation.w) - 1.0) < 0.01
            assert got["/left_ee/wrench"][-1][1].header.frame_id == "left_ee"
            # Sim time advances and stamps use it.
            c0, c1 = got["/clock"][0][1].clock, got["/clock"][-1][1].clock
            assert (c1.sec + c1.nanosec * 1e-9) - (c0.sec + c0.nanosec * 1e-9) > 1.0
            for cam in ("head", "left_wrist", "right_wrist"):
                img = got[f"/camera/{cam}/image_raw"][-1][1]
                assert (img.height, img.width, img.encoding, img.step) == (84, 84, "rgb8", 84 * 3)
                pixels = np.frombuffer(bytes(img.data), dtype=np.uint8).reshape(84, 84, 3)
                assert pixels.std() > 5.0, f"{cam} image is blank"

            def head_position() -> float:
                got.pop("/joint_states", None)
                spin_for(0.3)
                msg = got["/joint_states"][-1][1]
                return float(msg.position[list(msg.name).index("head_0")])

            names = list(rm.COMMAND_JOINTS)
            head = names.index("head_0")
            velocity = np.zeros(len(names))
            velocity[head] = 0.4
            position = np.zeros(len(names))

            # A command with a NaN, and one with a joint missing: refused, the head stays put.
            bad_nan = velocity.copy()
            bad_nan[names.index("left_arm_3")] = float("nan")
            start = head_position()
            for _ in range(20):
                cmd_pub.publish(_command(names, bad_nan, position))
                cmd_pub.publish(_command(names[:-1], velocity[:-1], position[:-1]))
                spin_for(0.05)
            assert abs(head_position() - start) < 0.01

            # A valid command moves head_0 at about 0.4 rad/s (sim time).
            start = head_position()
            for _ in range(20):
                cmd_pub.publish(_command(names, velocity, position))
                spin_for(0.05)
            moved = head_position() - start
            assert moved > 0.1, moved

            def call(service: str) -> Trigger.Response:
                client = node.create_client(Trigger, service)
                assert client.wait_for_service(timeout_sec=10.0), service
                future = client.call_async(Trigger.Request())
                end = time.monotonic() + 20
                while not future.done() and time.monotonic() < end:
                    executor.spin_once(timeout_sec=0.05)
                assert future.done(), service
                return future.result()

            success = call("/sim/task_success")
            assert success.success is False and "lift_tray" in success.message
            reset = call("/sim/reset_episode")
            assert reset.success and reset.message == "seed=1000001", reset.message
        finally:
            context.try_shutdown()
    logs = read_logs(tmp_path / "logs")
    assert "refused /wbc/joint_command" in logs and "not finite" in logs
    assert "Traceback" not in logs
