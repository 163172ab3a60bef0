"""Child process of test_message_transport: `publish` or `receive` mof_msgs over real DDS."""

from __future__ import annotations

import json
import sys
import time

import rclpy
from mof_msgs.msg import ActionChunk, RouterWeights
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

QOS = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE, durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)


def chunk_message(spec: dict) -> ActionChunk:
    msg = ActionChunk()
    msg.header.stamp.sec, msg.header.stamp.nanosec = spec["stamp"]
    msg.header.frame_id = "base"
    msg.dt = spec["dt"]
    msg.horizon, msg.action_dim = spec["horizon"], spec["action_dim"]
    msg.channel_names = spec["channel_names"]
    msg.actions = spec["actions"]
    return msg


def weights_message(spec: dict) -> RouterWeights:
    msg = RouterWeights()
    msg.header.stamp.sec, msg.header.stamp.nanosec = spec["stamp"]
    msg.expert_names = spec["expert_names"]
    msg.weights = spec["weights"]
    msg.per_step = spec["per_step"]
    msg.steps = spec["steps"]
    msg.mode = spec["mode"]
    return msg


def main() -> int:
    role, spec = sys.argv[1], json.loads(sys.argv[2])
    rclpy.init()
    node = rclpy.create_node(f"mof_test_{role}")
    try:
        if role == "publish":
            pub_c = node.create_publisher(ActionChunk, "/mof/action_chunk", QOS)
            pub_w = node.create_publisher(RouterWeights, "/mof/router_weights", QOS)
            pub_c.publish(chunk_message(spec["chunk"]))
            pub_w.publish(weights_message(spec["weights"]))
            # Transient-local keeps the samples for a late subscriber; stay alive until killed.
            while rclpy.ok():
                rclpy.spin_once(node, timeout_sec=0.1)
        else:
            got: dict = {}

            def on_chunk(m: ActionChunk) -> None:
                got["chunk"] = {"stamp": [m.header.stamp.sec, m.header.stamp.nanosec], "dt": m.dt,
                                "horizon": m.horizon, "action_dim": m.action_dim,
                                "channel_names": list(m.channel_names), "actions": [float(a) for a in m.actions],
                                "frame_id": m.header.frame_id}

            def on_weights(m: RouterWeights) -> None:
                got["weights"] = {"stamp": [m.header.stamp.sec, m.header.stamp.nanosec],
                                  "expert_names": list(m.expert_names), "weights": [float(w) for w in m.weights],
                                  "per_step": [float(w) for w in m.per_step], "steps": m.steps, "mode": m.mode}

            node.create_subscription(ActionChunk, "/mof/action_chunk", on_chunk, QOS)
            node.create_subscription(RouterWeights, "/mof/router_weights", on_weights, QOS)
            deadline = time.monotonic() + 30
            while len(got) < 2 and time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.1)
            print(json.dumps(got), flush=True)
            return 0 if len(got) == 2 else 1
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
