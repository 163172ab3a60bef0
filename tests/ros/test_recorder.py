"""mof_ros.recorder: messages published over real rclpy land in an MCAP file that mcap-ros2 decodes."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mof_ros import messages as m
from mof_ros.recorder import McapRecorder, TopicRecorder, message_definition, read_messages, read_metadata
from tests.ros.rosutil import RosProbe

pytestmark = pytest.mark.ros


def test_message_definition_lists_every_dependency_once() -> None:
    text = message_definition("nav_msgs/msg/Odometry")
    deps = [line[5:] for line in text.splitlines() if line.startswith("MSG: ")]
    assert len(deps) == len(set(deps))
    for needed in ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Pose", "geometry_msgs/Vector3"):
        assert needed in deps
    assert "MSG: mof_msgs" not in message_definition("mof_msgs/msg/RouterWeights")
    with pytest.raises(ValueError, match="no_such_pkg"):
        message_definition("no_such_pkg/msg/Foo")


def test_recorded_messages_decode_to_what_was_published(tmp_path, ros_domain_id: int) -> None:
    from mof_msgs.msg import RouterWeights
    from sensor_msgs.msg import JointState

    path = tmp_path / "run.mcap"
    recorder = McapRecorder(path, {"/mof/router_weights": "mof_msgs/msg/RouterWeights",
                                   "/joint_states": "sensor_msgs/msg/JointState"})
    per_step = np.random.default_rng(1).dirichlet(np.ones(4), size=16)
    with RosProbe(ros_domain_id, "mof_test_recorder") as probe:
        node = probe.node
        topic_recorder = TopicRecorder(node, recorder)
        pub_w = node.create_publisher(RouterWeights, "/mof/router_weights", 10)
        pub_j = node.create_publisher(JointState, "/joint_states", 10)
        deadline = time.monotonic() + 20.0
        sent = 0
        while time.monotonic() < deadline and recorder.counts["/mof/router_weights"] < 3:
            pub_w.publish(m.router_weights_to_msg(per_step, ["base_rel", "left", "right", "rel_traj"], "router",
                                                  1_000_000_000 + sent))
            pub_j.publish(m.joint_state_to_msg(["a", "b"], [0.5, -0.5], [0.0, 1.0], sent))
            sent += 1
            probe.executor.spin_once(timeout_sec=0.05)
        topic_recorder.destroy()
    recorder.add_metadata("episode", {"index": 0, "success": True})
    recorder.close()
    assert recorder.counts["/mof/router_weights"] >= 3

    weights = [msg for topic, _, msg in read_messages(path) if topic == "/mof/router_weights"]
    joints = [msg for topic, _, msg in read_messages(path, ["/joint_states"])]
    assert len(weights) == recorder.counts["/mof/router_weights"] and joints
    w = weights[0]
    assert list(w.expert_names) == ["base_rel", "left", "right", "rel_traj"] and w.steps == 16
    np.testing.assert_allclose(np.asarray(w.per_step).reshape(16, 4), per_step, atol=1e-6)
    np.testing.assert_allclose(w.weights, per_step[-4:].mean(axis=0), atol=1e-6)
    assert w.header.stamp.sec == 1
    assert list(joints[0].name) == ["a", "b"] and list(joints[0].position) == [0.5, -0.5]
    assert read_metadata(path, "episode") == [{"index": "0", "success": "True"}]


def test_unknown_topic_is_refused(tmp_path) -> None:
    with McapRecorder(tmp_path / "x.mcap", {"/odom": "nav_msgs/msg/Odometry"}) as rec:
        with pytest.raises(ValueError, match="/nope"):
            rec.write("/nope", b"", 0)


_RECORDER_PROCESS = """
import sys, rclpy
from mof_ros.recorder import McapRecorder, TopicRecorder
rclpy.init()
node = rclpy.create_node("mof_test_crash_recorder")
recorder = McapRecorder(sys.argv[1], {"/mof/router_weights": "mof_msgs/msg/RouterWeights"})
TopicRecorder(node, recorder)
recorder.add_metadata("episode", {"index": 0})
print("recording", flush=True)
rclpy.spin(node)
"""


def test_recording_killed_with_sigkill_is_readable_up_to_the_last_flush(tmp_path, ros_env, ros_domain_id) -> None:
    """A recorder process killed with SIGKILL (no `close`, no summary) leaves a readable file.

    The test publishes K messages, waits until the live file holds all K (the recorder flushes
    at least once a second of wall time), kills the process, and reads back exactly those K.
    """
    import signal
    import subprocess
    import sys

    from mof_msgs.msg import RouterWeights

    path = tmp_path / "run.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _RECORDER_PROCESS, str(path)], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    probe = RosProbe(ros_domain_id, "mof_test_crash_publisher")
    sent = 0
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "recording"
        pub = probe.node.create_publisher(RouterWeights, "/mof/router_weights", 100)
        deadline = time.monotonic() + 30.0
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pub.get_subscription_count() == 1, "the recorder never subscribed"
        weights = np.full((2, 4), 0.25)
        for sent in range(1, 41):
            pub.publish(m.router_weights_to_msg(weights, ["a", "b", "c", "d"], "router", sent * 1_000_000))
            time.sleep(0.01)
        seen: list = []
        while time.monotonic() < deadline and len(seen) < sent:
            time.sleep(0.2)
            seen = list(read_messages(path))  # the file is still being written: no summary yet
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        probe.close()
    assert proc.returncode == -signal.SIGKILL
    recovered = list(read_messages(path))
    stamps = [msg.header.stamp.nanosec for _, _, msg in recovered]
    assert stamps == [i * 1_000_000 for i in range(1, sent + 1)], "messages lost or reordered before the kill"
    assert {topic for topic, _, _ in recovered} == {"/mof/router_weights"}
    assert read_metadata(path, "episode") == [{"index": "0"}]


def test_file_cut_inside_a_chunk_reads_the_chunks_before_it(tmp_path) -> None:
    """A recording cut mid-chunk (a crash during a write) yields every message of the earlier chunks."""
    from rclpy.serialization import serialize_message

    path = tmp_path / "cut.mcap"
    rec = McapRecorder(path, {"/mof/router_weights": "mof_msgs/msg/RouterWeights"}, flush_every_messages=10)
    weights = np.full((2, 4), 0.25)
    for i in range(25):  # chunks of 10, 10, then 5 still buffered
        msg = m.router_weights_to_msg(weights, ["a", "b", "c", "d"], "router", i)
        rec.write("/mof/router_weights", serialize_message(msg), 1_000 + i)
    assert rec.flushed_count == 20
    size_two_chunks = path.stat().st_size
    rec.flush()
    assert rec.flushed_count == 25
    data = path.read_bytes()
    recovered = []
    for cut in range(size_two_chunks + 1, len(data), 7):  # the third chunk (or its index) cut anywhere
        path.write_bytes(data[:cut])
        with pytest.warns(UserWarning, match="incomplete record"):
            got = [msg.header.stamp.nanosec for _, _, msg in read_messages(path)]
        assert got in (list(range(20)), list(range(25))), cut  # whole chunks only, in order
        recovered.append(len(got))
    assert recovered[0] == 20 and recovered == sorted(recovered)  # a cut chunk is dropped, a whole one kept
