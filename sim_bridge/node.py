"""sim_bridge_node: the simulated RB-Y1 on ROS 2 (stands in for the robot's drivers).

Publishes (stamps are simulation time; /clock is the simulation clock):
  /clock (rosgraph_msgs/Clock), /joint_states (sensor_msgs/JointState, every robot joint but
  the base), /odom (nav_msgs/Odometry, odom → base, twist in base), /left_ee/wrench and
  /right_ee/wrench (geometry_msgs/WrenchStamped, external wrench in the EE frame) at
  ``state_rate``; /camera/{head,left_wrist,right_wrist}/image_raw (sensor_msgs/Image rgb8) at
  ``camera_rate`` of simulation time (rendering only then); /mof/object_poses
  (mof_msgs/ObjectPoses, the task's objects, `Task.objects`, in the base frame at the stamp:
  frame_id "base", the frame of the episode store's objects/<name>) at ``state_rate``, with
  the same stamp as /odom (on a real robot a pose estimator or motion capture publishes it).
Subscribes: /wbc/joint_command (sensor_msgs/JointState, docs/interfaces.md); a command that is
  not finite or has the wrong joints is refused and logged, never applied.
Services (std_srvs/Trigger):
  /sim/reset_episode: a new episode with the parameter ``seed`` when it is >= 0, else with the
    next seed of the held-out evaluation range (EVAL_SEEDS.start, +1, ...); the reply's message
    is ``seed=<n>``.
  /sim/task_success: success = the task's success check now; message says task and seed.

The node paces physics against the wall clock: each timer tick advances simulation time to
``real_time_factor`` × elapsed wall time (at most ``max_catch_up`` s per tick, so an overloaded
CPU slows the simulation instead of stalling it) and logs the achieved real-time factor. Its
timer runs on the steady clock, so it steps with ``use_sim_time`` true or false (it is the
source of /clock; its stamps are the simulation's time either way).

Lockstep (``lockstep``, on in config/sim_bridge.yaml): the controller computes each command for
one period Δt = 1/``state_rate`` from the state of its stamp, and its model of the robot (the
IK's displacement x = Δt·u, the latency compensation's Σ q̇_k Δt) holds only if the command is
applied over [stamp, stamp + Δt]. Free-running, a tick advances by whatever wall time passed
(10–50 ms on a loaded machine) with the one command that had arrived, so commands act late and
for the wrong length (measured in `mof sim`: 30–90 ms after their stamp in sim time, against
2 ms in the in-process loop). In lockstep a tick advances exactly Δt, and while the controller
follows the clock (its newest command is stamped at most `LOCKSTEP_FOLLOW_S` of sim time before
the time just published) the next tick waits for the command stamped at the time just published
— at most ``lockstep_timeout`` s of wall time, after which it steps with the command it has.
The simulation then slows down with the slowest of simulator and controller, each command acts
over its own period, and the loop behaves as the in-process one (`sim_bridge.closed_loop`)
whatever the load. With no controller on its clock (none yet, one that has gone silent, or
commands not stamped with the simulation's time) it only paces against the wall clock, one Δt
per tick.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from rclpy.clock import Clock as RosClock
from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from mof_core import robot_model as rm
from mof_core.rotation import matrix_to_quaternion
from sim_bridge.actuation import ActuationGains, JointCommand
from sim_bridge.model import CAMERA_NAMES, SimModelConfig
from sim_bridge.sim_env import SimEnv
from sim_bridge.tasks import EVAL_SEEDS

#: the task objects' poses (mof_msgs/ObjectPoses, base frame), what policy_node subscribes to.
OBJECT_POSES_TOPIC = "/mof/object_poses"
#: Lockstep waits for a controller whose newest command is at most this much sim time (s) older
#: than the clock: one that lags some ticks (it catches up while the simulator waits), not one
#: that stopped (the actuation's command timeout: a command this old is dropped anyway).
LOCKSTEP_FOLLOW_S = ActuationGains().command_timeout


def stamp_parts(t: float) -> tuple[int, int]:
    """(sec, nanosec) of ``t`` seconds, rounded to the nearest ns.

    The whole time is rounded first: ``int(t)`` and then the rounded fraction would, for a ``t``
    a hair below a whole second (the sum of 2 ms float steps), give nanosec 10⁹ → 0 with the old
    second, and the stamps (and /clock) would jump back 1 s now and then.
    """
    sec, nanosec = divmod(round(t * 1e9), 1_000_000_000)
    return int(sec), int(nanosec)


class SimBridgeNode(Node):
    def __init__(self) -> None:
        super().__init__("sim_bridge_node")
        from geometry_msgs.msg import WrenchStamped
        from nav_msgs.msg import Odometry
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import Image, JointState
        from std_srvs.srv import Trigger

        self._msg = {"Clock": Clock, "JointState": JointState, "Odometry": Odometry, "Wrench": WrenchStamped, "Image": Image}
        from mof_ros.parameters import declare_parameters, node_specs

        defaults = {
            "task": "lift_tray", "seed": -1, "model_path": "", "low_dim": False, "cameras": list(CAMERA_NAMES),
            "image_height": 84, "image_width": 84, "state_rate": 100.0, "camera_rate": 10.0,
            "real_time_factor": 1.0, "max_catch_up": 0.05, "report_period": 5.0,
            "lockstep": False, "lockstep_timeout": 0.2,
        }
        # descriptors (description, range, read-only but the seed), checked parameter files
        p = declare_parameters(self, node_specs("sim_bridge_node", defaults, "sim_bridge.yaml"))
        task = str(p["task"])
        self.seed_param = "seed"  # read at every reset: the one parameter that may change
        model_path = str(p["model_path"]) or None
        low_dim = bool(p["low_dim"])
        cameras = tuple(p["cameras"]) if not low_dim else ()
        image_size = (int(p["image_height"]), int(p["image_width"]))
        self.state_rate = float(p["state_rate"])
        self.camera_rate = float(p["camera_rate"])
        self.rtf_target = float(p["real_time_factor"])
        self.max_catch_up = float(p["max_catch_up"])
        self.report_period = float(p["report_period"])
        self.lockstep = bool(p["lockstep"])
        self.lockstep_timeout = float(p["lockstep_timeout"])
        for name, value, lo, hi in (
            ("state_rate", self.state_rate, 1.0, 1000.0),
            ("camera_rate", self.camera_rate, 0.1, 100.0),
            ("real_time_factor", self.rtf_target, 0.01, 100.0),
            ("max_catch_up", self.max_catch_up, 0.001, 1.0),
            ("lockstep_timeout", self.lockstep_timeout, 0.001, 10.0),
        ):
            if not lo <= value <= hi:
                raise ValueError(f"parameter {name}={value} outside [{lo}, {hi}]")
        self.env = SimEnv(task, SimModelConfig(model_path=model_path, cameras=cameras, image_size=image_size))
        #: Physics steps of one tick in lockstep: one state (= control) period.
        self._period_steps = max(1, round(1.0 / (self.state_rate * self.env.timestep)))
        #: Stamp (s) of the newest accepted command; the newest published time (lockstep).
        self._command_stamp = -math.inf
        self._published = -math.inf
        self._published_wall = time.monotonic()
        #: Ticks that waited the whole lockstep_timeout and stepped without the awaited command.
        self.lockstep_timeouts = 0
        self._next_eval_seed = EVAL_SEEDS.start
        self._reset(self._episode_seed())

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_clock = self.create_publisher(Clock, "/clock", qos)
        self.pub_joints = self.create_publisher(JointState, "/joint_states", qos)
        self.pub_odom = self.create_publisher(Odometry, "/odom", qos)
        self.pub_wrench = {s: self.create_publisher(WrenchStamped, f"/{s}_ee/wrench", qos) for s in ("left", "right")}
        self.pub_image = {c: self.create_publisher(Image, f"/camera/{c}/image_raw", qos) for c in cameras}
        from mof_msgs.msg import ObjectPoses

        self.pub_objects = self.create_publisher(ObjectPoses, OBJECT_POSES_TOPIC, qos)
        self.create_subscription(JointState, "/wbc/joint_command", self._on_command, qos)
        self.create_service(Trigger, "/sim/reset_episode", self._on_reset)
        self.create_service(Trigger, "/sim/task_success", self._on_success)
        self.refused = 0
        self.accepted = 0
        self._refusal_logged: dict[str, float] = {}
        self._wall0 = time.monotonic()
        self._sim0 = self.env.time
        self._report_wall = self._wall0
        self._report_sim = self._sim0
        self._next_camera = self.env.time
        # The simulator is the source of /clock: it steps on the steady clock whatever
        # use_sim_time says (a launch file commonly sets it on every node; a timer on the ROS
        # clock would then wait for the /clock only this node publishes, and never fire).
        self.create_timer(1.0 / self.state_rate, self._tick, clock=RosClock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f"task {task}, seed {self.env.seed}, cameras {list(cameras)} at {self.camera_rate} Hz, state at {self.state_rate} Hz"
        )

    # --------------------------------------------------------------------------- episodes
    def _episode_seed(self) -> int:
        seed = int(self.get_parameter(self.seed_param).value)
        if seed >= 0:
            return seed
        seed = self._next_eval_seed
        self._next_eval_seed += 1
        return seed

    def _reset(self, seed: int) -> None:
        self.env.reset(seed)
        self._wall0 = time.monotonic()
        self._sim0 = self.env.time
        self._next_camera = self.env.time
        self._report_wall, self._report_sim = self._wall0, self._sim0  # the rate report restarts too
        # the clock went back: the old episode's commands answer nothing of the new one
        self._command_stamp = -math.inf
        self._published = -math.inf

    def _on_reset(self, request: Any, response: Any) -> Any:
        try:
            seed = self._episode_seed()
            self._reset(seed)
        except ValueError as exc:
            response.success = False
            response.message = str(exc)
            return response
        response.success = True
        response.message = f"seed={seed}"
        self.get_logger().info(f"episode reset, seed {seed}")
        return response

    def _on_success(self, request: Any, response: Any) -> Any:
        response.success = self.env.success()
        response.message = f"task={self.env.task.name} seed={self.env.seed} t={self.env.time:.2f}"
        return response

    # --------------------------------------------------------------------------- commands
    def _on_command(self, msg: Any) -> None:
        try:
            command = JointCommand.from_message(list(msg.name), list(msg.velocity), list(msg.position))
        except ValueError as exc:
            self.refused += 1
            self._warn_refusal(str(exc))
            return
        self.accepted += 1
        self.env.set_command(command)
        self._command_stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        if self.lockstep and self._answers(self._published):
            self._tick()  # the awaited command: step now, not on the next timer tick

    def _warn_refusal(self, reason: str) -> None:
        """Log a refused command, at most once a second per distinct reason.

        A single call-site throttle would let one kind of bad command (say, a joint missing)
        hide another (a NaN) that arrives within the same second; each reason is reported.
        """
        now = time.monotonic()
        if now - self._refusal_logged.get(reason, -math.inf) < 1.0:
            return
        if len(self._refusal_logged) > 64:  # reasons carry joint names; keep the table bounded
            self._refusal_logged.clear()
        self._refusal_logged[reason] = now
        self.get_logger().warning(f"refused /wbc/joint_command (not applied): {reason}")

    # --------------------------------------------------------------------------- stepping
    def _tick(self) -> None:
        try:
            self._advance()
        except Exception:
            # A signal may shut the context down while a callback publishes; that is a stop,
            # not a failure. Anything else is re-raised.
            if self.context.ok():
                raise

    def _answers(self, t: float) -> bool:
        """Whether the newest command was computed on the clock ``t`` (stamped at ``t``, to 0.1 ms)."""
        return abs(self._command_stamp - t) < 1e-4

    def _awaiting_command(self, now: float) -> bool:
        """Lockstep: hold the next tick for the command of the time just published, if the
        controller follows this clock (`LOCKSTEP_FOLLOW_S`) and the wait is not over."""
        newest = self._published
        if not (newest - LOCKSTEP_FOLLOW_S <= self._command_stamp < newest - 1e-4):
            return False  # answered already, or no controller on this clock (yet): do not wait
        if now - self._published_wall < self.lockstep_timeout:
            return True
        self.lockstep_timeouts += 1
        return False

    def _advance(self) -> None:
        if self.lockstep:
            self._advance_lockstep()
            return
        now = time.monotonic()
        ideal = self._sim0 + (now - self._wall0) * self.rtf_target
        target = min(ideal, self.env.time + self.max_catch_up)
        h = self.env.timestep
        while self.env.time + 0.5 * h < target:
            self._physics_step()
        self._reanchor_if_behind(ideal, now)
        self._publish_state()
        self._report(now)

    def _physics_step(self) -> None:
        """One physics step, and the camera images when their period is due."""
        self.env.step()
        if self.pub_image and self.env.time + 0.5 * self.env.timestep >= self._next_camera:
            self._publish_images()
            self._next_camera += 1.0 / self.camera_rate

    def _reanchor_if_behind(self, ideal: float, now: float) -> None:
        """When the CPU falls behind, re-anchor so the simulation slows instead of racing later."""
        if ideal - self.env.time > self.max_catch_up:
            self._wall0 = now
            self._sim0 = self.env.time

    def _advance_lockstep(self) -> None:
        """One period Δt (module doc, "Lockstep"), when the wall schedule has reached it and the
        awaited command is in (or the wait timed out)."""
        now = time.monotonic()
        ideal = self._sim0 + (now - self._wall0) * self.rtf_target
        period = self._period_steps * self.env.timestep
        if ideal - self.env.time < 0.5 * period or self._awaiting_command(now):
            return
        for _ in range(self._period_steps):
            self._physics_step()
        self._reanchor_if_behind(ideal, now)
        self._publish_state()
        self._published = self.env.time
        self._published_wall = time.monotonic()
        self._report(now)

    def _report(self, now: float) -> None:
        if now - self._report_wall >= self.report_period:
            rtf = (self.env.time - self._report_sim) / (now - self._report_wall)
            lockstep = f", lockstep waits timed out {self.lockstep_timeouts}" if self.lockstep else ""
            self.get_logger().info(
                f"real-time factor {rtf:.2f} (sim t={self.env.time:.1f} s), commands accepted {self.accepted}, "
                f"refused {self.refused}{lockstep}"
            )
            self._report_wall = now
            self._report_sim = self.env.time

    def _stamp(self) -> Any:
        from builtin_interfaces.msg import Time

        sec, nanosec = stamp_parts(self.env.time)
        return Time(sec=sec, nanosec=nanosec)

    def _publish_state(self) -> None:
        stamp = self._stamp()
        clock = self._msg["Clock"]()
        clock.clock = stamp
        self.pub_clock.publish(clock)
        names, q, qd = self.env.joint_state()
        js = self._msg["JointState"]()
        js.header.stamp = stamp
        js.name = list(names)
        js.position = q.tolist()
        js.velocity = qd.tolist()
        self.pub_joints.publish(js)
        base = self.env.base_pose()
        twist = self.env.base_twist()
        odom = self._msg["Odometry"]()
        odom.header.stamp = stamp
        odom.header.frame_id = "odom"
        odom.child_frame_id = "base"
        pos = odom.pose.pose.position
        pos.x, pos.y, pos.z = (float(v) for v in base[:3, 3])
        ori = odom.pose.pose.orientation
        ori.x, ori.y, ori.z, ori.w = (float(c) for c in matrix_to_quaternion(base[:3, :3], scalar_first=False))
        lin, ang = odom.twist.twist.linear, odom.twist.twist.angular
        lin.x, lin.y, lin.z = (float(v) for v in twist[:3])
        ang.x, ang.y, ang.z = (float(v) for v in twist[3:])
        self.pub_odom.publish(odom)
        wrenches = self.env.wrench.compute_both(self.env.data)  # [f, τ] left, then right
        for k, side in enumerate(("left", "right")):
            force, torque = wrenches[6 * k : 6 * k + 3], wrenches[6 * k + 3 : 6 * k + 6]
            w = self._msg["Wrench"]()
            w.header.stamp = stamp
            w.header.frame_id = rm.EE_FRAMES[side].name
            w.wrench.force.x, w.wrench.force.y, w.wrench.force.z = (float(v) for v in force)
            w.wrench.torque.x, w.wrench.torque.y, w.wrench.torque.z = (float(v) for v in torque)
            self.pub_wrench[side].publish(w)
        self._publish_objects()

    def _publish_objects(self) -> None:
        from mof_ros import messages

        objects = self.env.object_poses_base()  # ᵇT_obj = (ᵒT_b)⁻¹ ᵒT_obj, the stamp's base frame
        if not objects:
            return
        stamp_ns = messages.stamp_to_ns(self._stamp())  # the stamp of /odom and /joint_states
        self.pub_objects.publish(messages.object_poses_to_msg(list(objects), np.stack(list(objects.values())), stamp_ns, "base"))

    def _publish_images(self) -> None:
        stamp = self._stamp()
        for name, image in self.env.render().items():
            msg = self._msg["Image"]()
            msg.header.stamp = stamp
            msg.header.frame_id = f"{name}_camera"
            msg.height, msg.width = int(image.shape[0]), int(image.shape[1])
            msg.encoding = "rgb8"
            msg.is_bigendian = 0
            msg.step = int(image.shape[1] * 3)
            msg.data = image.tobytes()
            self.pub_image[name].publish(msg)

    def destroy_node(self) -> None:
        self.env.close()
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    from mof_ros.runtime import run_node

    return run_node(SimBridgeNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
