"""controller_node driving sim_bridge_node (two processes, sim time): a chunk that lifts both hands
by 3 cm is tracked — status errors small while tracking, and the hands end where the chunk says."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mof_ros import stack
from sim_bridge.tasks import controller_overrides, make_task
from tests.ros.rosutil import RosProbe, executable, processes, read_logs, wait_for_nodes

pytestmark = pytest.mark.ros
TASK = "lift_tray"


def test_controller_tracks_a_chunk_in_the_simulator(ros_env, ros_domain_id, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from mof_msgs.msg import ActionChunk, ControllerStatus
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, qos_profile_sensor_data
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from mof_core.action_space import ActionLayout
    from mof_core.control.chunk import ActionChunkData
    from mof_ros import messages
    from tests.control.helpers import STATE_JOINTS, ee_poses, pinocchio_model

    sim = [executable("sim_bridge_node"), "--ros-args", "--params-file", "config/sim_bridge.yaml", "-p", "low_dim:=true",
           "-p", f"task:={TASK}"]
    ctl = [executable("controller_node"), "--ros-args", "--params-file", "config/controller.yaml",
           "--params-file", "config/controller_sim.yaml", "-p", "use_sim_time:=true",
           # what the task sets on the controller (lift_tray is fixed-base: only the upper body
           # moves), as `mof sim` runs it (the hands are compared in the base frame)
           *stack.parameter_args(controller_overrides(make_task(TASK)))]
    logs = tmp_path / "logs"
    with processes(sim, ctl, env=ros_env, log_dir=logs):
        wait_for_nodes(ros_domain_id, ["sim_bridge_node", "controller_node"], timeout=90)
        with RosProbe(ros_domain_id, "controller_sim_probe") as probe:
            node, executor = probe.node, probe.executor
            got: dict[str, object] = {}
            status: list[ControllerStatus] = []
            node.create_subscription(Clock, "/clock", lambda m: got.__setitem__("clock", m), qos_profile_sensor_data)
            node.create_subscription(JointState, "/joint_states", lambda m: got.__setitem__("joints", m), qos_profile_sensor_data)
            node.create_subscription(Odometry, "/odom", lambda m: got.__setitem__("odom", m), qos_profile_sensor_data)
            node.create_subscription(ControllerStatus, "/wbc/status", status.append, QoSProfile(depth=50))
            chunk_pub = node.create_publisher(ActionChunk, "/mof/action_chunk", QoSProfile(depth=10))

            def spin(seconds: float) -> None:
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    executor.spin_once(timeout_sec=0.01)

            def sim_now() -> float:
                c = got["clock"].clock  # type: ignore[attr-defined]
                return c.sec + c.nanosec * 1e-9

            def hands() -> list[np.ndarray]:
                js = messages.joint_state_from_msg(got["joints"])  # type: ignore[arg-type]
                return ee_poses(pinocchio_model(), js.positions(STATE_JOINTS))

            # Wait for a steady start: 1 s of sim time in which every status is idle (the sim
            # settles its scene first; readings may arrive out of order across topics then).
            deadline = time.monotonic() + 90
            while True:
                if time.monotonic() > deadline:
                    last = (status[-1].mode, status[-1].reason) if status else None
                    raise AssertionError(f"controller not steadily idle: {last}\n{read_logs(logs)}")
                spin(0.1)
                if not ({"clock", "joints", "odom"} <= set(got) and status):
                    continue
                stamps = [(s.header.stamp.sec + s.header.stamp.nanosec * 1e-9, s.mode) for s in status]
                if stamps[-1][0] - stamps[0][0] >= 1.0 and all(m == "idle" for _, m in stamps):
                    break
                if any(m != "idle" for _, m in stamps):
                    status.clear()
            start = hands()  # base frame
            lift = np.array([0.0, 0.0, 0.03])
            layout = ActionLayout.bimanual()
            actions = np.zeros((16, layout.dim))
            ramp = np.clip(np.arange(16) / 8.0, 0.0, 1.0)  # up by 3 cm over 1.6 s, then hold
            for side, T in zip(("left", "right"), start):
                arm = layout.arm(side)
                actions[:, arm.position] = T[:3, 3] + np.outer(ramp, lift)
                actions[:, arm.rot_col1], actions[:, arm.rot_col2] = T[:3, 0], T[:3, 1]
                actions[:, arm.gripper.start] = 0.0
            t0 = sim_now()
            chunk_pub.publish(messages.action_chunk_to_msg(ActionChunkData(round(t0 * 1e9), 0.2, actions, layout.channel_names)))
            status.clear()
            deadline = time.monotonic() + 180  # liveness only
            while (not status or sim_now() < t0 + 3.0) and time.monotonic() < deadline:
                spin(0.1)
            assert sim_now() >= t0 + 3.0, f"sim time did not advance 3 s\n{read_logs(logs)}"
            # Statuses from the chunk's arrival on (its first tracking cycle), however long its
            # transport took on a loaded machine, counted in sim time: the controller runs at
            # 100 Hz of sim time, so >= 1 s of it gives > 50 statuses even if some were missed.
            def stamp(s) -> float:  # type: ignore[no-untyped-def]
                return s.header.stamp.sec + s.header.stamp.nanosec * 1e-9

            first = next((stamp(s) for s in status if s.mode == "tracking"), None)
            assert first is not None, ([(s.mode, s.reason) for s in status][-3:], read_logs(logs))
            status = [s for s in status if stamp(s) >= first]
            assert stamp(status[-1]) - first >= 1.0 and len(status) > 50, (first, stamp(status[-1]), len(status))
            # On this shared 2-core machine a sensor topic can arrive late (DDS threads starved)
            # and the controller then holds, as it must; anything else than tracking or such a
            # hold is a failure, and it must have tracked nearly all the time.
            other = [s for s in status if s.mode != "tracking"]
            assert all(s.mode == "holding" and " s old " in s.reason for s in other), (
                [(s.mode, s.reason) for s in other][:3], read_logs(logs))  # fmt: skip
            assert len(other) <= 0.2 * len(status), [(s.mode, s.reason) for s in other][:3]
            tracking = [s for s in status if s.mode == "tracking"]
            worst = max(max(s.left_position_error, s.right_position_error) for s in tracking)
            # (a loaded machine delays states and commands by several cycles, which raises the
            # error of the 3 cm move: 8 mm was seen at load 5; a broken controller is off by cm)
            assert worst < 1.5e-2, f"status tracking error {worst * 1000:.1f} mm"
            end = hands()
            for k in range(2):
                np.testing.assert_allclose(end[k][:3, 3], start[k][:3, 3] + lift, atol=3e-3)
    assert "Traceback" not in read_logs(logs)
