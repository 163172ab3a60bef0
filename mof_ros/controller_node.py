"""controller_node: the 100 Hz whole-body controller on ROS 2 (a thin shell around
`mof_core.control.controller.WholeBodyController`).

Subscribes /mof/action_chunk (mof_msgs/ActionChunk), /joint_states (sensor_msgs/JointState),
/odom (nav_msgs/Odometry), /left_ee/wrench and /right_ee/wrench (geometry_msgs/WrenchStamped);
publishes /wbc/joint_command (sensor_msgs/JointState, velocities) every cycle once the first
chunk has given a gripper command (before it, nothing: a zero command would open a hand that a
task starts closed on an object; the robot's command timeout keeps it still), and
/wbc/status (mof_msgs/ControllerStatus) every ``status_every_n_cycles`` cycles; serves
/wbc/reset_guard (std_srvs/Trigger).

Parameters: every field of `ControllerConfig` under its dotted name (``ik.position_weight``,
``guard.force_limit_n``, ...), defaults from the dataclass, normally loaded from
config/controller.yaml with ``--ros-args --params-file``. The timer runs on the node's clock, so
``use_sim_time:=true`` makes the controller follow /clock.

The node converts messages (mof_ros.messages) and calls the core; a message the converters refuse
is reported to the core, which holds the robot and says why on /wbc/status. Every input is first
shown to the core with the node's clock (`WholeBodyController.from_before_rewind`): a clock gone
back (a simulator reset) starts the new episode at once, and a message sent before the rewind and
delivered after it (a wrench, joint states, odometry or a chunk stamped on the old clock, so "in
the future") is dropped with a DEBUG line, counted in ``controller.leftovers``; a future stamp
the rewind does not explain is refused and logged as ever.

Threads: one. The timer, /clock, the subscriptions and the service run on a
`SingleThreadedExecutor`, so every call into the core is atomic without a lock. Each input callback
is a conversion of tens of µs, far inside the 10 ms period. Not rclpy's `MultiThreadedExecutor`:
in Jazzy's rclpy (7.1.x) its spin loop re-submits callbacks that are queued but not yet running and
does not wait while one is, a busy loop that holds the GIL against its own workers (ros2/rclpy#1452,
fixed upstream by #1547 after 7.1). Measured here with it: the node at 83 % of a core, the commands
of a lockstep simulator 9 ms late at the median and 56 ms at p90, a sixth of the ticks unanswered
for the simulator's whole wait, a real-time factor of 0.13-0.17 on a quiet machine. The chunk
arrives serialized (``raw=True``) and is refused by its byte size before it is deserialized: a
40 MB chunk costs the time to take its bytes (one late cycle), not the 0.6 s of converting them.
Python's garbage collector runs after each cycle's command is published, not inside a cycle
(`mof_core.control.gc_policy.OutOfLoopCollector`). ``realtime_priority:=N`` (1–99) puts that one
thread under SCHED_FIFO where the process may (`mof_core.control.realtime`); refused, it logs why
and runs on at normal priority.
"""

from __future__ import annotations

import re
import sys

from geometry_msgs.msg import WrenchStamped
from mof_msgs.msg import ActionChunk, ControllerStatus
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rclpy.serialization import deserialize_message
from rclpy.time import Time
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from mof_core import robot_model
from mof_core.control.chunk import SUPPORTED_LAYOUTS, ns_to_seconds
from mof_core.control.config import NODE_NAME, ControllerConfig
from mof_core.control.controller import TRACKING, ControllerStatusData, WholeBodyController
from mof_core.control.gc_policy import OutOfLoopCollector
from mof_core.control.realtime import request_realtime
from mof_ros import messages
from mof_ros.parameters import declare_parameters, node_specs
from mof_ros.runtime import run_node

_NUMBERS = re.compile(r"-?\d+(\.\d+)?")
#: Bytes a serialized chunk may take beyond its float32 actions (header, frame ids, channel names).
_CHUNK_OVERHEAD_BYTES = 64 * 1024
#: Odometry readings the subscription queues (0.64 s at 100 Hz; the core keeps as many early ones).
_ODOM_QUEUE = 64


class ControllerNode(Node):
    """Parameters, subscriptions, the control timer and message conversion; nothing else."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        # descriptors (description, range, read-only), checked parameter files: mof_ros.parameters
        flat = declare_parameters(self, node_specs(NODE_NAME, ControllerConfig().to_flat(), "controller.yaml"))
        self.config = ControllerConfig.from_flat(flat)  # ValueError names a bad parameter
        self.controller = WholeBodyController(self.config)
        max_dim = max(layout.dim for layout in SUPPORTED_LAYOUTS)
        self._max_chunk_values = self.config.scheduler.max_horizon * max_dim
        self._max_chunk_bytes = 4 * self._max_chunk_values + _CHUNK_OVERHEAD_BYTES
        reliable = QoSProfile(depth=10)
        self.create_subscription(ActionChunk, "/mof/action_chunk", self._on_chunk_bytes, reliable, raw=True)
        sensor_qos = qos_profile_sensor_data
        self.create_subscription(JointState, "/joint_states", self._on_joint_states, sensor_qos)
        # Odometry keeps more than the sensor profile's 5 readings: a chunk is anchored at the
        # reading of its stamp, and an executor held up for longer than 5 readings (a loaded
        # machine, right after a reset when the simulator runs on without waiting for commands)
        # lost it: "no odometry at t=0.550: the history starts at 0.590", a replan period held.
        odom_qos = QoSProfile(history=sensor_qos.history, depth=_ODOM_QUEUE, reliability=sensor_qos.reliability,
                              durability=sensor_qos.durability)
        self.create_subscription(Odometry, "/odom", self._on_odom, odom_qos)
        self.create_subscription(WrenchStamped, "/left_ee/wrench", self._on_left_wrench, sensor_qos)
        self.create_subscription(WrenchStamped, "/right_ee/wrench", self._on_right_wrench, sensor_qos)
        self.command_pub = self.create_publisher(JointState, "/wbc/joint_command", reliable)
        self.status_pub = self.create_publisher(ControllerStatus, "/wbc/status", reliable)
        self.create_service(Trigger, "/wbc/reset_guard", self._on_reset_guard)
        self._command = JointState()
        self._command.name = list(robot_model.COMMAND_JOINTS)
        self._cycle = 0
        self._last_log_key = ""
        self.timer = self.create_timer(self.config.dt, self._on_timer)
        # Start-up objects frozen, automatic collection off: `_on_timer` collects after publishing.
        self._collector = OutOfLoopCollector()
        self._collector.enter()
        self.get_logger().info(
            f"controller at {self.config.rate_hz:g} Hz, model {self.config.model_path or 'default'}, "
            f"guard {self.config.guard.force_limit_n:g} N / {self.config.guard.torque_limit_nm:g} N·m, "
            f"QP assembled in {self._describe_assembly()}"
        )
        # This thread runs the executor, so the control timer; DDS's threads exist already and
        # keep normal scheduling (the policy is per thread, inherited only by new threads).
        if self.config.realtime_priority:
            refused = request_realtime(self.config.realtime_priority)
            if refused:
                self.get_logger().warn(f"realtime_priority: {refused}")
            else:  # "" means read back as SCHED_FIFO at that priority
                self.get_logger().info(f"control thread under SCHED_FIFO priority {self.config.realtime_priority}")

    def _describe_assembly(self) -> str:
        ik = self.controller.ik
        return "C" if ik.assembly == "c" else f"numpy ({ik.assembly_note})"

    def _now(self) -> float:
        return ns_to_seconds(self.get_clock().now().nanoseconds)

    # ---------------------------------------------------------------------------- inputs
    def _refuse_chunk(self, reason: str) -> None:
        self.controller.input_fault("chunk", reason)
        self.get_logger().warn(f"action chunk refused: {reason}")

    def _on_chunk_bytes(self, serialized: bytes) -> None:
        """The serialized chunk: refused by its size before anything is converted."""
        if len(serialized) > self._max_chunk_bytes:
            self._refuse_chunk(
                f"chunk too large: {len(serialized)} bytes, more than scheduler.max_horizon "
                f"{self.config.scheduler.max_horizon} × {self._max_chunk_values // self.config.scheduler.max_horizon} "
                f"float32 actions allow ({self._max_chunk_bytes} bytes)"
            )
            return
        try:
            msg = deserialize_message(serialized, ActionChunk)
        except Exception as exc:  # a malformed CDR buffer
            self._refuse_chunk(f"chunk could not be deserialized: {exc}")
            return
        self._on_chunk(msg)

    def _on_chunk(self, msg: ActionChunk) -> None:
        n = len(msg.actions)
        if n != int(msg.horizon) * int(msg.action_dim) or n > self._max_chunk_values:
            self._refuse_chunk(
                f"chunk too large or inconsistent: {n} actions for horizon×action_dim = "
                f"{msg.horizon}×{msg.action_dim} (at most {self._max_chunk_values})"
            )
            return
        try:
            chunk = messages.action_chunk_from_msg(msg)
        except ValueError as exc:
            self._refuse_chunk(str(exc))
            return
        if self._from_before_rewind("chunk", ns_to_seconds(chunk.stamp_ns)):
            return
        reason = self.controller.submit_chunk(chunk, self._now())
        if reason:
            self.get_logger().warn(f"action chunk refused: {reason}")

    def _on_joint_states(self, msg: JointState) -> None:
        try:
            data = messages.joint_state_from_msg(msg)
        except ValueError as exc:
            self.controller.input_fault("joint_states", str(exc))
            return
        stamp = ns_to_seconds(data.stamp_ns)
        if not self._from_before_rewind("joint_states", stamp):
            self.controller.set_joint_state(stamp, data.names, data.position)

    def _on_odom(self, msg: Odometry) -> None:
        try:
            data = messages.odometry_from_msg(msg)
        except ValueError as exc:
            self.controller.input_fault("odom", str(exc))
            return
        stamp = ns_to_seconds(data.stamp_ns)
        if not self._from_before_rewind("odom", stamp):
            self.controller.set_odom(stamp, data.pose)

    def _on_left_wrench(self, msg: WrenchStamped) -> None:
        self._on_wrench("left", msg)

    def _on_right_wrench(self, msg: WrenchStamped) -> None:
        self._on_wrench("right", msg)

    def _on_wrench(self, side: str, msg: WrenchStamped) -> None:
        try:
            stamp_ns, wrench = messages.wrench_from_msg(msg)
        except ValueError as exc:
            self.controller.input_fault(f"{side}_wrench", str(exc))
            return
        expected = robot_model.EE_FRAMES[side].name
        if msg.header.frame_id not in (expected, ""):
            self.controller.input_fault(f"{side}_wrench", f"frame_id {msg.header.frame_id!r}, expected {expected!r}")
            return
        stamp = ns_to_seconds(stamp_ns)
        if not self._from_before_rewind(f"{side}_wrench", stamp):
            self.controller.set_wrench(side, stamp, wrench[:3], wrench[3:])

    def _from_before_rewind(self, source: str, stamp: float) -> bool:
        """Whether the core takes this input for a leftover from before a clock rewind (module
        doc): then it is dropped, with a DEBUG line."""
        now = self._now()
        if not self.controller.from_before_rewind(source, stamp, now):
            return False
        self.get_logger().debug(
            f"dropped {source} stamped {stamp:.3f} s, {stamp - now:.3f} s ahead of the clock: sent before it went "
            f"back from {self.controller.leftovers.before:.3f} s (leftovers so far {self.controller.leftovers.total})"
        )
        return True

    def _on_reset_guard(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        was = self.controller.guard.latched
        self.controller.reset_guard()
        response.success = True
        response.message = "guard released" if was else "guard was not latched"
        self.get_logger().info(f"/wbc/reset_guard: {response.message}")
        return response

    # ---------------------------------------------------------------------------- cycle
    def _on_timer(self) -> None:
        now_msg = self.get_clock().now()
        try:
            out = self.controller.step(ns_to_seconds(now_msg.nanoseconds))
        except Exception as exc:  # a bug must not leave the last velocities applied: hold
            self.get_logger().error(f"controller step failed, holding: {type(exc).__name__}: {exc}")
            out = self.controller.fail_safe(ns_to_seconds(now_msg.nanoseconds), f"internal error: {type(exc).__name__}: {exc}")
        valid = out.command_valid
        velocity = out.velocity.tolist()
        position = [*out.position.tolist(), *out.gripper.tolist()]
        if valid:  # before the first chunk there is no gripper command to hold
            cmd = self._command
            cmd.header.stamp = now_msg.to_msg()
            cmd.velocity = [*velocity, 0.0, 0.0]
            cmd.position = position
            self.command_pub.publish(cmd)
        status = out.status
        key = status.mode + ":" + _NUMBERS.sub("#", status.reason)
        if key != self._last_log_key:  # log each change of mode or kind of reason once
            self._last_log_key = key
            if status.mode == TRACKING:
                self.get_logger().info("tracking")
            else:
                self.get_logger().warn(f"{status.mode}: {status.reason}")
        self._cycle += 1
        if self._cycle % self.config.status_every_n_cycles == 0:
            self.status_pub.publish(self._status_msg(status, now_msg))
        self._collector.after_cycle()  # the command is out: the rest of the period is slack

    def _status_msg(self, status: ControllerStatusData, now_msg: Time) -> ControllerStatus:
        msg = ControllerStatus()
        msg.header.stamp = now_msg.to_msg()
        msg.mode = status.mode
        msg.reason = status.reason
        msg.guard_latched = bool(status.guard_latched)
        msg.guard_side = status.guard_side
        w = status.guard_wrench
        msg.guard_wrench.force.x, msg.guard_wrench.force.y, msg.guard_wrench.force.z = (float(v) for v in w[:3])
        msg.guard_wrench.torque.x, msg.guard_wrench.torque.y, msg.guard_wrench.torque.z = (float(v) for v in w[3:])
        msg.left_position_error = float(status.left_position_error)
        msg.right_position_error = float(status.right_position_error)
        msg.left_orientation_error = float(status.left_orientation_error)
        msg.right_orientation_error = float(status.right_orientation_error)
        msg.qp_solve_time = float(status.qp_solve_time)
        msg.chunk_age = float(status.chunk_age)
        return msg


def main(args: list[str] | None = None) -> int:
    return run_node(ControllerNode, args)  # one thread: see the module doc


if __name__ == "__main__":
    sys.exit(main())
