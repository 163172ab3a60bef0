"""policy_node: sensor topics in, /mof/action_chunk and /mof/router_weights out.

Thin by design: it converts messages (`mof_ros.messages`), holds parameters and timers, and calls
`mof_core.policy_runner.PolicyRunner`, which owns the observation history, the forward kinematics
and the policy. Inference runs on a worker thread so the executor keeps receiving sensor data
while the policy denoises; the executor thread never waits for it.

Subscribes: ``joint_states_topic`` (sensor_msgs/JointState), ``odom_topic`` (nav_msgs/Odometry),
``camera_topic_template`` formatted with each camera the checkpoint uses (sensor_msgs/Image),
``object_poses_topic`` (mof_msgs/ObjectPoses, base frame) only when the checkpoint observes
objects (its config's ``objects``), and, when ``pointcloud_topic`` is set (the real robot's head
point map, in the base frame), sensor_msgs/PointCloud2, resampled to the checkpoint's
``points/<camera>`` size.
Publishes: /mof/action_chunk (mof_msgs/ActionChunk), /mof/router_weights (mof_msgs/RouterWeights).
Service: /mof/reset (std_srvs/Trigger): start a new episode (clear the observation history).

Two kinds of policy (parameter ``policy``):
- ``learned`` (default): the checkpoint at ``checkpoint``.
- ``scripted``: the scripted demonstrator of ``task`` (`sim_bridge.scripted_policy.ScriptedPolicy`,
  through `mof_core.planner_policy.PlannerPolicy`), planned from the live observation (EE poses
  by forward kinematics of /joint_states, /odom, the task's object poses) and published exactly
  as a learned policy's chunks (same topic, stamp, ``horizon``, ``action_dt``, frame, replan
  period). /mof/router_weights stays silent: a script has no router. The upper bound of the
  loop, for debugging a robot setup before any training.

Parameters (config/policy.yaml): policy, checkpoint, task, horizon (scripted only), device, dtype,
replan_period, action_dt, max_obs_age, obs_tolerance (0: half of action_dt), check_period,
num_threads, model_path, frame_id, topics. A missing checkpoint, or one whose
layout/observations/horizon do not fit, stops the node at start with the reason (exit code 1).
Observations that are missing or older than max_obs_age give a throttled warning naming the
stream, and no chunk.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from typing import Any

from mof_msgs.msg import ActionChunk, ObjectPoses, RouterWeights
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, JointState, PointCloud2
from std_srvs.srv import Trigger

from mof_core.policy_node_config import NODE_NAME, PolicyNodeConfig
from mof_ros import messages
from mof_ros.parameters import declare_parameters, node_specs

CHUNK_TOPIC = "/mof/action_chunk"
ROUTER_TOPIC = "/mof/router_weights"
RESET_SERVICE = "/mof/reset"


class PolicyNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        p = self._declare_parameters()
        node_config = PolicyNodeConfig(**p)  # refuses a bad value naming the parameter
        kind = node_config.policy

        import torch

        from mof_core.policy_runner import SCRIPTED_MODE, PolicyRunner
        from mof_core.proprio import ProprioceptionModel

        torch.set_num_threads(int(p["num_threads"]))
        policy: Any
        if kind == "scripted":
            from mof_core.planner_policy import PlannerPolicy
            from sim_bridge.scripted_policy import ScriptedPolicy

            if not p["task"]:
                raise ValueError("policy:=scripted needs the task: -p task:=<lift_tray|serving|pouring>")
            scripted = ScriptedPolicy(str(p["task"]), horizon=int(p["horizon"]), action_dt=float(p["action_dt"]))
            policy = PlannerPolicy(scripted, scripted.layout, scripted.horizon, scripted.action_dt, scripted.task.objects)
            source = f"the scripted demonstrator of {p['task']}"
        else:
            from mof_core.policy.inference import load_policy_for_inference

            if not p["checkpoint"]:
                raise ValueError("parameter 'checkpoint' is empty: give the path of a trained MoF checkpoint "
                                 "(or -p policy:=scripted -p task:=<name>)")
            # one copy of the weights, in the inference dtype; FileNotFoundError / ValueError name the problem
            policy = load_policy_for_inference(p["checkpoint"], p["device"], p["dtype"])
            source = f"{p['checkpoint']} on {p['device']} ({p['dtype']})"
        self._scripted_mode = SCRIPTED_MODE
        config = node_config.runner_config()
        proprio = ProprioceptionModel(p["model_path"] or None)
        self.runner = PolicyRunner(policy, config, proprio)
        self.frame_id = str(p["frame_id"])

        sensor_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.create_subscription(JointState, p["joint_states_topic"], self._on_joint_state, sensor_qos)
        self.create_subscription(Odometry, p["odom_topic"], self._on_odom, sensor_qos)
        for camera in self.runner.cameras:
            topic = str(p["camera_topic_template"]).format(camera=camera)
            self.create_subscription(Image, topic, self._image_callback(camera), sensor_qos)
        if self.runner.point_clouds and not p["pointcloud_topic"]:
            raise ValueError(f"the checkpoint needs point clouds {list(self.runner.point_clouds)}: set pointcloud_topic")
        if p["pointcloud_topic"]:
            self.create_subscription(PointCloud2, p["pointcloud_topic"], self._on_pointcloud, sensor_qos)
        if self.runner.objects:  # only a policy that observes objects listens for them
            self.create_subscription(ObjectPoses, p["object_poses_topic"], self._on_object_poses, sensor_qos)
        self.chunk_pub = self.create_publisher(ActionChunk, CHUNK_TOPIC, 10)
        self.router_pub = self.create_publisher(RouterWeights, ROUTER_TOPIC, 10)
        self.create_service(Trigger, RESET_SERVICE, self._on_reset)

        self._busy = threading.Lock()
        self._worker: threading.Thread | None = None
        self.chunks_published = 0
        self.create_timer(float(p["check_period"]), self._on_timer)
        self.get_logger().info(
            f"loaded {source}: horizon {self.runner.horizon}, "
            f"{self.runner.n_obs_steps} obs steps, keys {list(self.runner.obs_keys)}, "
            f"replan every {config.replan_period} s"
        )

    def _declare_parameters(self) -> dict[str, Any]:
        # the defaults have one home, PolicyNodeConfig (config/policy.yaml repeats them; a test checks)
        defaults = PolicyNodeConfig().to_parameters()
        # descriptors (description, range, read-only), checked parameter files: mof_ros.parameters
        return declare_parameters(self, node_specs(NODE_NAME, defaults, "policy.yaml"))

    # ------------------------------------------------------------------------------- inputs
    def _on_joint_state(self, msg: JointState) -> None:
        try:
            js = messages.joint_state_from_msg(msg)
            self.runner.add_joint_state(js.stamp_ns, js.names, js.position)
        except (ValueError, KeyError) as exc:
            self.get_logger().warning(f"ignoring joint state: {exc}", throttle_duration_sec=2.0)

    def _on_odom(self, msg: Odometry) -> None:
        try:
            odom = messages.odometry_from_msg(msg)
            self.runner.add_base_pose(odom.stamp_ns, odom.pose)
        except ValueError as exc:
            self.get_logger().warning(f"ignoring odometry: {exc}", throttle_duration_sec=2.0)

    def _image_callback(self, camera: str) -> Callable[[Image], None]:
        def on_image(msg: Image) -> None:
            try:
                self.runner.add_image(camera, messages.stamp_to_ns(msg.header.stamp), messages.image_from_msg(msg))
            except ValueError as exc:
                self.get_logger().warning(f"ignoring {camera} image: {exc}", throttle_duration_sec=2.0)

        return on_image

    def _on_pointcloud(self, msg: PointCloud2) -> None:
        try:
            stamp_ns, frame_id, xyz = messages.pointcloud_from_msg(msg)
            for camera in self.runner.point_clouds:  # the real config has one: the head's
                self.runner.add_points(camera, stamp_ns, xyz, frame_id)
        except ValueError as exc:
            self.get_logger().warning(f"ignoring point cloud: {exc}", throttle_duration_sec=2.0)

    def _on_object_poses(self, msg: ObjectPoses) -> None:
        try:
            objects = messages.object_poses_from_msg(msg)
            self.runner.add_objects(objects.stamp_ns, objects.names, objects.poses, objects.frame_id)
        except ValueError as exc:
            self.get_logger().warning(f"ignoring object poses: {exc}", throttle_duration_sec=2.0)

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.runner.reset()
        response.success = True
        response.message = "observation history cleared"
        self.get_logger().info("reset: new episode")
        return response

    # ------------------------------------------------------------------------------- planning
    def _on_timer(self) -> None:
        now_ns = self.get_clock().now().nanoseconds
        if self._busy.locked() or not self.runner.due(now_ns):
            return
        self._busy.acquire()
        self._worker = threading.Thread(target=self._plan, args=(now_ns,), name="mof-inference", daemon=True)
        self._worker.start()

    def _plan(self, now_ns: int) -> None:
        from mof_core.obs_history import ObservationError

        try:
            chunk = self.runner.plan(now_ns)
            # the clock now, not at planning: a sim reset may have rewound it during inference
            if not self.runner.accept(chunk, self.get_clock().now().nanoseconds):
                self.get_logger().info("dropped a chunk planned before the last reset or clock rewind")
                return
            self.chunk_pub.publish(messages.action_chunk_to_msg(dataclasses.replace(chunk.data, frame_id=self.frame_id)))
            self.chunks_published += 1
            if chunk.mode == self._scripted_mode:  # a script has no router: the topic stays silent
                self.get_logger().info(
                    f"chunk {self.chunks_published} at t={chunk.data.stamp_ns / 1e9:.2f} s (scripted): planning latency "
                    f"{chunk.latency_s * 1e3:.0f} ms"
                )
                return
            rw = messages.router_weights_to_msg(chunk.router_per_step, chunk.expert_names, chunk.mode, chunk.data.stamp_ns)
            rw.header.frame_id = self.frame_id
            self.router_pub.publish(rw)
            weights = ", ".join(f"{n} {w:.2f}" for n, w in zip(chunk.expert_names, rw.weights))
            self.get_logger().info(
                f"chunk {self.chunks_published} at t={chunk.data.stamp_ns / 1e9:.2f} s: inference latency "
                f"{chunk.latency_s * 1e3:.0f} ms; router [{weights}]"
            )
        except ObservationError as exc:
            self.get_logger().warning(f"no chunk: {exc}", throttle_duration_sec=2.0)
        except ValueError as exc:
            self.get_logger().error(f"no chunk: {exc}", throttle_duration_sec=2.0)
        except Exception as exc:  # a policy bug must not kill the node silently: report, publish nothing
            if not self.context.ok():
                return  # the node is stopping (a signal shut the context down during inference): no error
            self.get_logger().error(f"no chunk: inference failed: {type(exc).__name__}: {exc}")
        finally:
            self._busy.release()

    def destroy_node(self) -> None:
        worker = self._worker
        if worker is not None and worker.is_alive():
            worker.join(timeout=5.0)
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    from mof_ros.runtime import run_node

    return run_node(PolicyNode, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
