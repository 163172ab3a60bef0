"""sim_bridge_node in its own process: topics arrive in another process with the declared types
and their declared rates counted in sim time, images are real renders, commands move the robot,
bad commands are refused (logged, not applied), the reset / success services answer, and it steps
(publishes an advancing /clock) with ``use_sim_time:=true`` too.

Nothing here measures wall-clock rates (the machine is shared): how much sim time passes per
wall second is the node's business; what is checked is what happens per second of sim time.
Wall-clock bounds are liveness timeouts only."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from tests.ros.rosutil import RosProbe, executable, processes, read_logs, wait_for_nodes

pytestmark = pytest.mark.ros


def _command(names, velocity, position):  # type: ignore[no-untyped-def]
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.name = list(names)
    msg.velocity = [float(v) for v in velocity]
    msg.position = [float(p) for p in position]
    return msg


def _seconds(stamp) -> float:  # type: ignore[no-untyped-def]
    return stamp.sec + stamp.nanosec * 1e-9


def test_sim_bridge_node_topics_commands_services(ros_env, ros_domain_id, tmp_path) -> None:
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image, JointState
    from std_srvs.srv import Trigger

    from mof_core import robot_model as rm

    cmd = [executable("sim_bridge_node"), "--ros-args", "--params-file", "config/sim_bridge.yaml", "-p", "seed:=-1"]
    with processes(cmd, env=ros_env, log_dir=tmp_path / "logs"):
        wait_for_nodes(ros_domain_id, ["sim_bridge_node"], timeout=60)
        with RosProbe(ros_domain_id, "sim_bridge_probe") as probe:
            node, executor = probe.node, probe.executor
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
            sim_t = [0.0]  # the newest /clock (s of sim time)
            node.create_subscription(Clock, "/clock", lambda m: sim_t.__setitem__(0, _seconds(m.clock)), 10)

            def spin_until(what: str, condition, timeout: float = 60.0) -> None:  # type: ignore[no-untyped-def]
                deadline = time.monotonic() + timeout  # liveness only
                while not condition():
                    assert time.monotonic() < deadline, f"timed out waiting for {what}\n{read_logs(tmp_path / 'logs')}"
                    executor.spin_once(timeout_sec=0.01)

            def spin_sim(seconds: float, each=None) -> None:  # type: ignore[no-untyped-def]
                """Spin until ``seconds`` of sim time have passed (calling ``each`` every spin)."""
                end = sim_t[0] + seconds
                deadline = time.monotonic() + 60.0 + 10.0 * seconds  # liveness only
                while sim_t[0] < end:
                    assert time.monotonic() < deadline, f"sim time stopped at {sim_t[0]}\n{read_logs(tmp_path / 'logs')}"
                    if each is not None:
                        each()
                    executor.spin_once(timeout_sec=0.01)

            # Wait for the first messages on every topic, then count over 3 s of sim time.
            spin_until("every topic", lambda: len(got) == len(topics))
            got.clear()
            spin_until("a /clock", lambda: "/clock" in got)
            t_start = sim_t[0]
            spin_sim(3.0)
            span = sim_t[0] - t_start
            for topic, typ in topics.items():
                assert all(isinstance(m, typ) for _, m in got[topic]), topic
            # State topics: one message each per tick, every stamp a /clock tick, stamps increasing;
            # a tick advances at most max_catch_up (0.05 s) of sim time, so even a slowed simulation
            # gives >= 20 per sim second (100 at real time); a loaded subscriber may miss a few.
            clock_stamps = {_seconds(m.clock) for _, m in got["/clock"]}
            for t in ("/joint_states", "/odom", "/left_ee/wrench", "/right_ee/wrench"):
                stamps = [_seconds(m.header.stamp) for _, m in got[t]]
                assert np.all(np.diff(stamps) > 0), t
                assert len(set(stamps) & clock_stamps) >= 0.9 * len(stamps), t
                assert len(stamps) >= 0.5 * 20.0 * span, (t, len(stamps), span)
            # Cameras: rendered on a 0.1 s grid of sim time (camera_rate 10 Hz), whatever the wall rate.
            for t in [t for t in topics if t.startswith("/camera")]:
                stamps = np.array([_seconds(m.header.stamp) for _, m in got[t]])
                steps = np.diff(stamps) / 0.1
                assert np.all(np.round(steps) >= 1) and np.all(np.abs(steps - np.round(steps)) < 0.05), (t, steps)
                assert 0.5 * 10.0 * span <= len(stamps) <= 10.0 * span + 2, (t, len(stamps), span)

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

            def head_position() -> tuple[float, float]:
                """(sim time, head_0) of a joint state received from now on."""
                got.pop("/joint_states", None)
                spin_until("a joint state", lambda: "/joint_states" in got)
                msg = got["/joint_states"][-1][1]
                return _seconds(msg.header.stamp), float(msg.position[list(msg.name).index("head_0")])

            names = list(rm.COMMAND_JOINTS)
            head = names.index("head_0")
            velocity = np.zeros(len(names))
            velocity[head] = 0.4
            position = np.zeros(len(names))

            # A command with a NaN, and one with a joint missing, for 1 s of sim time: refused, the head stays put.
            bad_nan = velocity.copy()
            bad_nan[names.index("left_arm_3")] = float("nan")

            def send_bad() -> None:
                cmd_pub.publish(_command(names, bad_nan, position))
                cmd_pub.publish(_command(names[:-1], velocity[:-1], position[:-1]))

            _, start = head_position()
            spin_sim(1.0, send_bad)
            assert abs(head_position()[1] - start) < 0.01

            # A valid command for 1 s of sim time moves head_0 at about 0.4 rad/s of sim time.
            t0, start = head_position()
            spin_sim(1.0, lambda: cmd_pub.publish(_command(names, velocity, position)))
            t1, end = head_position()
            rate = (end - start) / (t1 - t0)
            print(f"head_0 moved at {rate:.3f} rad/s of sim time over {t1 - t0:.2f} s")
            assert 0.2 < rate < 0.45, (rate, t1 - t0)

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
    logs = read_logs(tmp_path / "logs")
    assert "refused /wbc/joint_command" in logs and "not finite" in logs
    assert "Traceback" not in logs


def test_sim_bridge_node_steps_with_use_sim_time(ros_env, ros_domain_id, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """With use_sim_time:=true (as a launch file sets on every node) the simulator still steps:
    /clock messages keep coming and their time advances (it steps on the steady clock)."""
    from rosgraph_msgs.msg import Clock

    cmd = [executable("sim_bridge_node"), "--ros-args", "--params-file", "config/sim_bridge.yaml",
           "-p", "low_dim:=true", "-p", "use_sim_time:=true"]
    with processes(cmd, env=ros_env, log_dir=tmp_path / "logs"):
        wait_for_nodes(ros_domain_id, ["sim_bridge_node"], timeout=60)
        with RosProbe(ros_domain_id, "sim_time_probe") as probe:
            node, executor = probe.node, probe.executor
            clocks: list[float] = []
            node.create_subscription(Clock, "/clock", lambda m: clocks.append(_seconds(m.clock)), 10)
            deadline = time.monotonic() + 60  # liveness only
            while len(clocks) < 100 and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
    assert len(clocks) >= 100, f"{len(clocks)} /clock messages\n{read_logs(tmp_path / 'logs')}"
    assert np.all(np.diff(clocks) > 0) and clocks[-1] - clocks[0] > 0.5, clocks[:3] + clocks[-3:]


def test_stamps_never_go_back_at_a_whole_second() -> None:
    from sim_bridge.node import stamp_parts

    assert stamp_parts(2.9999999996) == (3, 0)  # int() and the fraction apart gave (2, 0): 1 s back
    assert stamp_parts(2.5) == (2, 500_000_000)
    t, previous = 0.0, (-1, 0)
    for _ in range(5000):  # 10 s of 2 ms steps, summed as the simulator sums them
        t += 0.002
        assert stamp_parts(t) > previous
        previous = stamp_parts(t)


def test_lockstep_applies_each_command_over_its_own_period(ros_env, ros_domain_id, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """In lockstep (config/sim_bridge.yaml) a controller that answers every /clock late — here
    30 ms of wall time, three state periods — still has each command act over exactly one period:
    every tick advances 10 ms of sim time, and the head moves by Σ v Δt of the commands it was
    sent. Free-running, the sim would step on for the 30 ms and apply each command about three
    times as long (the cause of the three-process lift_tray failures, docs/loop.md)."""
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from mof_core import robot_model as rm

    names = list(rm.COMMAND_JOINTS)
    head = names.index("head_0")
    # the first n_sync answers are zeros: the probe starts behind the free-running clock and
    # catches up while the simulator waits (answers to older clocks are superseded unapplied)
    period, speed, n_sync, n_pattern, n_settle = 0.01, 0.4, 20, 100, 40
    cmd = [executable("sim_bridge_node"), "--ros-args", "--params-file", "config/sim_bridge.yaml", "-p", "low_dim:=true"]
    with processes(cmd, env=ros_env, log_dir=tmp_path / "logs"):
        wait_for_nodes(ros_domain_id, ["sim_bridge_node"], timeout=60)
        with RosProbe(ros_domain_id, "lockstep_probe") as probe:
            node, executor = probe.node, probe.executor
            pub = node.create_publisher(JointState, "/wbc/joint_command", 10)
            heads: list[tuple[float, float]] = []
            node.create_subscription(
                JointState, "/joint_states",
                lambda m: heads.append((_seconds(m.header.stamp), float(m.position[list(m.name).index("head_0")]))), 10,
            )  # fmt: skip
            answered: list[tuple[float, float]] = []  # (stamp, head velocity) of every command sent

            def answer(msg) -> None:  # type: ignore[no-untyped-def]
                """A slow controller: the command for this clock, 30 ms (wall) after it came."""
                time.sleep(0.03)
                k = len(answered)
                velocity = np.zeros(len(names))
                if n_sync <= k < n_sync + n_pattern and k % 5 == 0:
                    velocity[head] = speed
                command = _command(names, velocity, np.zeros(len(names)))
                command.header.stamp = msg.clock
                pub.publish(command)
                answered.append((_seconds(msg.clock), float(velocity[head])))

            node.create_subscription(Clock, "/clock", answer, 1)  # the newest clock, as a timer on it
            deadline = time.monotonic() + 120  # liveness only
            while len(answered) < n_sync + n_pattern + n_settle:
                assert time.monotonic() < deadline, f"{len(answered)} commands sent\n{read_logs(tmp_path / 'logs')}"
                executor.spin_once(timeout_sec=0.05)
    stamps = np.array([s for s, _ in answered])
    # Once the probe follows the clock, every tick is one period (free-running: ~3 periods).
    steps = np.diff(stamps[n_sync:])
    assert np.allclose(steps, period, atol=1e-6), np.round(steps[np.abs(steps - period) > 1e-6], 4)
    # Each command acted over its own period: the head moved Σ v Δt (free-running: ~3× as far).
    before = [q for s, q in heads if s <= stamps[n_sync] + 1e-6]  # the state the first velocity started from
    settled = stamps[n_sync + n_pattern] + 0.2  # the last velocity command and 0.2 s of zeros after it
    after = [q for s, q in heads if s >= settled]
    assert before and after, (len(heads), stamps[n_sync], settled, heads[-1][0])
    expected = sum(v for _, v in answered) * period
    moved = after[-1] - before[-1]
    print(f"head moved {moved:.4f} rad for Σ v Δt = {expected:.4f} rad over {stamps[-1] - stamps[n_sync]:.2f} s of sim time")
    assert abs(moved - expected) < 0.05 * expected, (moved, expected)
    assert "Traceback" not in read_logs(tmp_path / "logs")
