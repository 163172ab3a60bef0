"""mof_ros.recorder: messages published over real rclpy land in an MCAP file that mcap-ros2 decodes."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mof_ros import messages as m
from mof_ros.recorder import McapRecorder, TopicRecorder, message_definition, read_messages, read_metadata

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
    import rclpy
    from mof_msgs.msg import RouterWeights
    from rclpy.context import Context
    from sensor_msgs.msg import JointState

    path = tmp_path / "run.mcap"
    recorder = McapRecorder(path, {"/mof/router_weights": "mof_msgs/msg/RouterWeights",
                                   "/joint_states": "sensor_msgs/msg/JointState"})
    context = Context()
    rclpy.init(context=context, domain_id=ros_domain_id)
    per_step = np.random.default_rng(1).dirichlet(np.ones(4), size=16)
    try:
        node = rclpy.create_node("mof_test_recorder", context=context)
        topic_recorder = TopicRecorder(node, recorder)
        pub_w = node.create_publisher(RouterWeights, "/mof/router_weights", 10)
        pub_j = node.create_publisher(JointState, "/joint_states", 10)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + 20.0
        sent = 0
        while time.monotonic() < deadline and recorder.counts["/mof/router_weights"] < 3:
            pub_w.publish(m.router_weights_to_msg(per_step, ["base_rel", "left", "right", "rel_traj"], "router",
                                                  1_000_000_000 + sent))
            pub_j.publish(m.joint_state_to_msg(["a", "b"], [0.5, -0.5], [0.0, 1.0], sent))
            sent += 1
            executor.spin_once(timeout_sec=0.05)
        topic_recorder.destroy()
        node.destroy_node()
    finally:
        context.try_shutdown()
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
