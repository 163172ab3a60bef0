"""The full ROS-free cycle on a kinematic RB-Y1: tracking, anchoring in odom, the guard in the
loop, the admittance offset, the head, and every kind of bad input holding the robot."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pinocchio as pin
import pytest

from mof_core import robot_model as rm
from mof_core.control.chunk import ActionChunkData
from mof_core.control.config import ControllerConfig, IKConfig
from mof_core.control.controller import HOLDING, IDLE, LATCHED, TRACKING, ControlOutput, WholeBodyController
from tests.control.helpers import (
    STATE_JOINTS,
    KinematicRobot,
    chunk_from_poses,
    ee_poses,
    home_positions,
    pinocchio_model,
    planar_pose,
    translated,
)

DT = 0.01


def make(config: ControllerConfig | None = None) -> tuple[WholeBodyController, KinematicRobot]:
    controller = WholeBodyController(config or ControllerConfig(), pinocchio_model())
    return controller, KinematicRobot(controller)


def home_chunk(stamp: float, move: Callable[[int], np.ndarray] | None = None, **kw) -> ActionChunkData:  # type: ignore[no-untyped-def]
    """Chunk holding the home EE poses (base frame); ``move(i)`` offsets the left hand."""
    left, right = ee_poses(pinocchio_model(), home_positions())
    return chunk_from_poses(stamp, lambda i: (translated(left, move(i)) if move else left, right), **kw)


def start_tracking(controller: WholeBodyController, robot: KinematicRobot, t: float = 0.0, **kw) -> float:  # type: ignore[no-untyped-def]
    robot.feed(t)
    assert controller.step(t).status.mode == IDLE
    assert controller.submit_chunk(home_chunk(t, **kw), t) == ""
    t = robot.run(t, 5, DT)
    assert controller.mode == TRACKING, controller.output.status.reason
    return t


def test_idle_until_the_first_chunk_and_command_layout() -> None:
    controller, robot = make()
    robot.feed(0.0)
    out = controller.step(0.0)
    assert out.status.mode == IDLE and "no action chunk" in out.status.reason
    assert out.names == rm.COMMAND_JOINTS and out.velocity.shape == (24,) and not out.velocity.any()
    assert not out.command_valid  # no gripper command to hold yet: nothing is sent
    assert out.status.chunk_age == -1.0


def test_tracks_a_moving_target_and_settles_on_the_last_one() -> None:
    controller, robot = make()
    speed = np.array([0.05, 0.03, -0.02])  # m/s in the base frame, 16 steps of 0.2 s
    t = start_tracking(controller, robot, move=lambda i: speed * 0.2 * i)
    errors = []
    t = robot.run(t, 300, DT, lambda _t, out: errors.append(out.status.left_position_error))
    # the error seen before each solve is the command's motion over one cycle (about 6 cm/s ·
    # 10 ms): the dead-beat IK closes the rest every cycle
    assert max(errors) < 1e-3
    t = robot.run(t, 150, DT)  # the chunk ended at 3.0 s: the filter settles on the last target
    left_target = translated(ee_poses(pinocchio_model(), home_positions())[0], speed * 0.2 * 15)
    left_now = ee_poses(pinocchio_model(), robot.joints, robot.base)[0]
    assert np.linalg.norm(left_now[:3, 3] - left_target[:3, 3]) < 1e-3  # 1 Hz filter: e^-(1.5 s·2π) left
    assert controller.mode == TRACKING


def test_targets_are_anchored_in_odom_at_the_chunk_stamp() -> None:
    """A chunk stamped at t_s is expressed in the base frame at t_s; driving the base afterwards
    must not move the targets in the world."""
    controller, _ = make(ControllerConfig(inputs=dataclasses.replace(ControllerConfig().inputs, require_wrench=False)))
    left, right = ee_poses(pinocchio_model(), home_positions())
    poses = {t: planar_pose(0.1 * t, 0.05 * t, 0.2 * t) for t in np.round(np.arange(0.0, 1.01, 0.01), 2)}
    for t, P in poses.items():
        controller.set_odom(t, P)
    controller.set_joint_state(1.0, STATE_JOINTS, home_positions())
    target = translated(left, np.array([0.03, 0.0, 0.0]))
    stamp = 0.555  # between odom samples: interpolated
    assert controller.submit_chunk(chunk_from_poses(stamp, lambda i: (target, right)), 1.0) == ""
    P_stamp = planar_pose(0.1 * stamp, 0.05 * stamp, 0.2 * stamp)
    np.testing.assert_allclose(controller.queue.positions[0, 0], (P_stamp @ target)[:3, 3], atol=1e-6)
    np.testing.assert_allclose(controller.queue.rotations[0, 1], (P_stamp @ right)[:3, :3], atol=1e-6)
    # the base is now somewhere else; the queued (odom) targets stay where they were put
    out = controller.step(1.0)
    assert out.status.mode == TRACKING, out.status.reason
    np.testing.assert_allclose(controller.queue.positions[-1, 0], (P_stamp @ target)[:3, 3], atol=1e-6)


def test_a_chunk_ahead_of_late_odometry_waits_for_it_and_is_anchored_at_its_stamp() -> None:
    """The odometry stream lags the policy's (a loaded robot computer): a chunk stamped at t_s
    arrives while the newest odometry is from 0.2 s before t_s. It must not be refused (which held
    the robot for a whole replan period in `mof sim`): the current chunk goes on, and the new one
    is anchored with the odometry *at its stamp* once that arrives — not with the older pose."""
    controller, _ = make(ControllerConfig(inputs=dataclasses.replace(ControllerConfig().inputs, require_wrench=False)))
    left, right = ee_poses(pinocchio_model(), home_positions())

    def pose_at(t: float) -> np.ndarray:
        return planar_pose(0.1 * t, 0.05 * t, 0.2 * t)

    for t in np.round(np.arange(0.0, 1.01, 0.01), 2):
        controller.set_odom(float(t), pose_at(float(t)))
    controller.set_joint_state(1.0, STATE_JOINTS, home_positions())
    assert controller.submit_chunk(chunk_from_poses(0.9, lambda i: (left, right)), 1.0) == ""
    assert controller.step(1.0).status.mode == TRACKING
    first = controller.queue.positions[0, 0].copy()
    target = translated(left, np.array([0.03, 0.0, 0.0]))
    stamp = 1.2  # odometry is in up to 1.0 only
    assert controller.submit_chunk(chunk_from_poses(stamp, lambda i: (target, right)), 1.2) == ""
    # Not yet anchored: the previous chunk is still what the robot tracks.
    np.testing.assert_allclose(controller.queue.positions[0, 0], first)
    for t in np.round(np.arange(1.01, 1.21, 0.01), 2):
        controller.set_odom(float(t), pose_at(float(t)))
    controller.set_joint_state(1.21, STATE_JOINTS, home_positions())
    out = controller.step(1.21)
    assert out.status.mode == TRACKING, out.status.reason
    np.testing.assert_allclose(controller.queue.positions[0, 0], (pose_at(stamp) @ target)[:3, 3], atol=1e-6)


def test_a_chunk_sent_before_the_first_odometry_waits_for_it() -> None:
    """The policy plans from its own (fresher) odometry before the controller's first reading
    has arrived: the first chunk waits and is anchored at its stamp, not refused (a refusal held
    the robot for a replan period, and the next chunk then jumped to where the plan had got)."""
    controller, _ = make(ControllerConfig(inputs=dataclasses.replace(ControllerConfig().inputs, require_wrench=False)))
    left, right = ee_poses(pinocchio_model(), home_positions())
    base = planar_pose(0.4, -0.2, 0.3)
    assert controller.submit_chunk(chunk_from_poses(0.0, lambda i: (left, right)), 0.0) == ""
    assert controller.step(0.0).status.mode == HOLDING  # no joint states or odometry yet
    for t in (0.0, 0.01, 0.02):
        controller.set_odom(t, base)
    controller.set_joint_state(0.02, STATE_JOINTS, home_positions())
    out = controller.step(0.02)
    assert out.status.mode == TRACKING, out.status.reason
    np.testing.assert_allclose(controller.queue.positions[0, 0], (base @ left)[:3, 3], atol=1e-9)


def test_a_chunk_whose_odometry_never_comes_is_refused_after_the_chunk_timeout() -> None:
    # A long odometry timeout, so that the refusal is what the status reports (a stale stream
    # holds first otherwise).
    inputs = dataclasses.replace(ControllerConfig().inputs, require_wrench=False, odom_timeout_s=30.0)
    controller, _ = make(ControllerConfig(inputs=inputs))
    left, right = ee_poses(pinocchio_model(), home_positions())
    controller.set_odom(0.0, planar_pose(0.0, 0.0, 0.0))
    assert controller.submit_chunk(chunk_from_poses(0.3, lambda i: (left, right)), 0.3) == ""
    timeout = controller.config.scheduler.chunk_timeout_s
    now = 0.3 + timeout + 0.01
    controller.set_joint_state(now, STATE_JOINTS, home_positions())
    out = controller.step(now)
    assert out.status.mode == HOLDING and "no odometry at its stamp" in out.status.reason, out.status.reason
    assert not out.velocity.any()


def test_a_chunk_outside_the_odometry_history_is_refused() -> None:
    inputs = dataclasses.replace(ControllerConfig().inputs, odom_history_s=0.5)
    controller, robot = make(dataclasses.replace(ControllerConfig(), inputs=inputs))
    t = start_tracking(controller, robot)  # a chunk has been anchored: the base may have moved since
    t = robot.run(t, 200, DT)
    reason = controller.submit_chunk(home_chunk(t - 1.5), t)  # 1.5 s ago: odometry kept for 0.5 s
    assert "cannot anchor" in reason
    out = controller.step(t)
    assert out.status.mode == HOLDING and "cannot anchor" in out.status.reason


def _first_chunk_before_the_history(drift: np.ndarray) -> tuple[WholeBodyController, KinematicRobot, ControlOutput]:
    """`mof sim` (a CI run): the policy's first chunk, stamped 0.55 on readings the controller never
    got, is anchored once the controller's history holds 1.76 … 2.0 only. The base stands at a
    non-trivial pose and moves by ``drift`` (x, y, yaw) per reading over the history."""
    controller, robot = make(ControllerConfig(inputs=dataclasses.replace(ControllerConfig().inputs, require_wrench=False)))
    left, right = ee_poses(pinocchio_model(), home_positions())
    assert controller.submit_chunk(chunk_from_poses(0.55, lambda i: (left, right)), 0.55) == ""  # no odometry yet
    start = planar_pose(0.4, -0.2, 0.3)
    for k, stamp in enumerate(np.round(np.arange(1.76, 2.005, 0.01), 2)):
        robot.base = start @ planar_pose(*(k * drift))
        robot.feed(float(stamp))
    return controller, robot, controller.step(2.0)


def test_a_first_chunk_before_the_odometry_history_is_anchored_where_the_base_stood_still() -> None:
    controller, _, out = _first_chunk_before_the_history(np.array([1e-5, 0.0, 1e-5]))  # sensor noise
    assert out.status.mode == TRACKING, out.status.reason
    left = ee_poses(pinocchio_model(), home_positions())[0]
    np.testing.assert_allclose(controller.queue.positions[0, 0], (planar_pose(0.4, -0.2, 0.3) @ left)[:3, 3], atol=1e-9)


@pytest.mark.parametrize("drift", [np.array([2e-4, 0.0, 0.0]), np.array([0.0, 0.0, 3e-4])], ids=["driven", "turned"])
def test_a_first_chunk_before_the_odometry_history_of_a_moving_base_is_refused(drift: np.ndarray) -> None:
    # 24 readings: 4.8 mm or 7.2 mrad away from the earliest, beyond the 2 mm / 5 mrad at rest
    _, _, out = _first_chunk_before_the_history(drift)
    assert out.status.mode == HOLDING and "cannot anchor" in out.status.reason, out.status.reason
    assert "the history starts at 1.760" in out.status.reason
    assert not out.velocity.any()


def test_guard_latches_in_the_cycle_that_sees_the_wrench_and_releases_only_on_reset() -> None:
    controller, robot = make()
    t = start_tracking(controller, robot, move=lambda i: np.array([0.02, 0.0, 0.0]) * i)
    t = robot.run(t, 20, DT)
    assert np.abs(controller.output.velocity).max() > 1e-3  # moving
    robot.force[1] = [0.0, 125.0, 0.0]  # over 120 N on the right wrist, read before this cycle
    t += DT
    robot.feed(t)
    out = controller.step(t)
    assert out.status.mode == LATCHED and out.status.guard_latched and out.status.guard_side == "right"
    assert not out.velocity.any()
    np.testing.assert_allclose(out.status.guard_wrench[:3], [0.0, 125.0, 0.0])
    robot.force[1] = 0.0
    def still_latched(_t: float, o: ControlOutput) -> None:
        assert o.status.mode == LATCHED and not o.velocity.any()

    robot.run(t, 50, DT, still_latched)
    t += 50 * DT
    controller.reset_guard()
    t = robot.run(t, 1, DT)
    assert controller.mode == TRACKING and not controller.output.status.guard_latched


def test_torque_trips_the_guard_on_the_left() -> None:
    controller, robot = make()
    t = start_tracking(controller, robot)
    robot.torque[0] = [12.5, 0.0, 0.0]
    t = robot.run(t, 1, DT)
    assert controller.output.status.mode == LATCHED and controller.output.status.guard_side == "left"


def test_constant_wrench_gives_the_offset_the_stiffness_predicts() -> None:
    controller, robot = make()
    t = start_tracking(controller, robot)
    force = np.array([6.0, -9.0, 3.0])  # tool frame, N
    robot.force[0] = force
    robot.run(t, 150, DT)
    left_ref = ee_poses(pinocchio_model(), home_positions())[0]
    left_now = ee_poses(pinocchio_model(), robot.joints, robot.base)[0]
    # the hand yields along the force by F/K (K = 300 N/m), in the world: R_ee F / K
    np.testing.assert_allclose(left_now[:3, 3] - left_ref[:3, 3], left_now[:3, :3] @ force / 300.0, atol=2e-4)
    right_ref = ee_poses(pinocchio_model(), home_positions())[1]
    right_now = ee_poses(pinocchio_model(), robot.joints, robot.base)[1]
    assert np.linalg.norm(right_now[:3, 3] - right_ref[:3, 3]) < 2e-4


def test_grippers_follow_the_chunk_and_hold_their_last_command() -> None:
    controller, robot = make()
    robot.feed(0.0)
    left, right = ee_poses(pinocchio_model(), home_positions())
    controller.submit_chunk(chunk_from_poses(0.0, lambda i: (left, right), grippers=(0.25, 0.75)), 0.0)
    robot.run(0.0, 3, DT)
    np.testing.assert_allclose(controller.output.gripper, [0.25, 0.75], atol=1e-6)
    controller.set_joint_state(0.03, STATE_JOINTS, np.full(len(STATE_JOINTS), np.nan))
    out = controller.step(0.04)
    assert out.status.mode == HOLDING and out.command_valid
    np.testing.assert_allclose(out.gripper, [0.25, 0.75], atol=1e-6)


def test_head_points_at_the_look_at_point() -> None:
    controller, robot = make()
    point = np.array([1.2, 0.4, 0.7])  # base frame == odom here
    left, right = ee_poses(pinocchio_model(), home_positions())
    robot.feed(0.0)
    controller.submit_chunk(chunk_from_poses(0.0, lambda i: (left, right), look_at=point), 0.0)
    robot.run(0.0, 500, DT)
    model = pinocchio_model()
    data = model.createData()
    from tests.control.helpers import full_configuration

    pin.framesForwardKinematics(model, data, full_configuration(model, robot.joints, robot.base))
    head = data.oMf[model.getFrameId("link_head_2")]
    direction = point - head.translation
    cos = head.rotation[:, 0] @ direction / np.linalg.norm(direction)
    assert np.degrees(np.arccos(min(cos, 1.0))) < 3.0


def test_chunk_timeout_holds() -> None:
    controller, robot = make()
    t = start_tracking(controller, robot)
    robot.run(t, int(ControllerConfig().scheduler.chunk_timeout_s / DT) + 5, DT)
    assert controller.mode == HOLDING and "no chunk newer" in controller.output.status.reason


# ---------------------------------------------------------------------------------- bad input
Inject = Callable[[WholeBodyController, KinematicRobot, float], float]


def _bad_chunk(fn: Callable[[ActionChunkData, float], ActionChunkData]) -> Inject:
    def inject(c: WholeBodyController, r: KinematicRobot, t: float) -> float:
        assert c.submit_chunk(fn(home_chunk(t), t), t)  # refused, with a reason
        return t

    return inject


def _unbuildable(build: Callable[[ActionChunkData], object]) -> Inject:
    """A message that makes no valid chunk: controller_node's converter refuses it (ValueError)
    and reports it as an input fault, the path `controller_node._on_chunk` takes."""

    def inject(c: WholeBodyController, r: KinematicRobot, t: float) -> float:
        with pytest.raises(ValueError) as refused:
            build(home_chunk(t))
        c.input_fault("chunk", str(refused.value))
        return t

    return inject


def _later_without(*missing: str) -> Inject:
    """0.2 s later, every sensor but ``missing`` (joints, odom, left, right) reports."""

    def inject(c: WholeBodyController, r: KinematicRobot, t: float) -> float:
        t += 0.2
        if "joints" not in missing:
            c.set_joint_state(t, STATE_JOINTS, r.joints)
        if "odom" not in missing:
            c.set_odom(t, r.base)
        for side in ("left", "right"):
            if side not in missing:
                c.set_wrench(side, t, np.zeros(3), np.zeros(3))
        return t

    return inject


def _call(fn: Callable[[WholeBodyController, KinematicRobot, float], object]) -> Inject:
    def inject(c: WholeBodyController, r: KinematicRobot, t: float) -> float:
        fn(c, r, t)
        return t

    return inject


BAD_INPUTS: dict[str, tuple[Inject, str]] = {
    "nan chunk": (_unbuildable(lambda c: dataclasses.replace(c, actions=np.where(np.arange(c.horizon)[:, None] == 4, np.nan, c.actions))),
                  "non-finite"),
    "inf chunk": (_unbuildable(lambda c: dataclasses.replace(c, actions=np.full_like(c.actions, np.inf))), "non-finite"),
    "wrong size chunk": (_unbuildable(lambda c: ActionChunkData.from_flat(
        c.stamp_ns, c.dt, c.horizon, c.action_dim, c.channel_names, c.actions.ravel()[:-20], c.frame_id)), "expected horizon"),
    "unknown layout": (_bad_chunk(lambda c, t: dataclasses.replace(c, channel_names=tuple(f"c{i}" for i in range(20)))),
                       "unknown channel layout"),
    "out-of-order chunk": (_bad_chunk(lambda c, t: dataclasses.replace(c, stamp_ns=round((t - 0.5) * 1e9))), "out-of-order"),
    "stale chunk": (_call(lambda c, r, t: c.submit_chunk(home_chunk(t - 0.02), t + 6.0)), "stale"),
    "converter refused chunk": (_call(lambda c, r, t: c.input_fault("chunk", "ActionChunk.actions has 3 values")), "refused"),
    "joint missing": (_call(lambda c, r, t: c.set_joint_state(t, STATE_JOINTS[1:], r.joints[1:])), "lack"),
    "joint nan": (_call(lambda c, r, t: c.set_joint_state(t, STATE_JOINTS, np.where(np.arange(24) == 3, np.nan, r.joints))), "not finite"),
    "joint states old": (_later_without("joints"), "joint states are"),
    "joint outside limits": (_call(lambda c, r, t: c.set_joint_state(t, STATE_JOINTS, np.where(np.arange(24) == 1, 3.0, r.joints))), "outside their limits"),
    "odom nan": (_call(lambda c, r, t: c.set_odom(t + 0.001, np.full((4, 4), np.nan))), "not finite"),
    "odom not a rotation": (_call(lambda c, r, t: c.set_odom(t + 0.001, np.diag([2.0, 1.0, 1.0, 1.0]))), "rotation"),
    "odom old": (_later_without("odom"), "odometry is"),
    "wrench nan": (_call(lambda c, r, t: c.set_wrench("left", t, [np.nan, 0.0, 0.0], [0.0, 0.0, 0.0])), "left wrench is not finite"),
    "wrench old": (_later_without("right"), "right wrench is"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_holds_the_robot_and_says_why(case: str) -> None:
    inject, words = BAD_INPUTS[case]
    controller, robot = make()
    t = start_tracking(controller, robot, move=lambda i: np.array([0.02, 0.0, 0.0]) * i)
    t = robot.run(t, 10, DT)
    assert np.abs(controller.output.velocity).max() > 1e-4
    t += DT
    robot.feed(t)
    t = inject(controller, robot, t)
    out = controller.step(t)
    assert out.status.mode == HOLDING, (case, out.status.mode, out.status.reason)
    assert words in out.status.reason, (case, out.status.reason)
    assert not out.velocity.any() and out.command_valid


def test_qp_failure_holds() -> None:
    config = dataclasses.replace(ControllerConfig(), ik=IKConfig(qp_iteration_limit=1))
    controller, robot = make(config)
    robot.feed(0.0)
    controller.submit_chunk(home_chunk(0.0, move=lambda i: np.array([0.3, 0.2, 0.1])), 0.0)
    robot.run(0.0, 30, DT)
    out = controller.output
    assert out.status.mode == HOLDING and "QP failed" in out.status.reason and not out.velocity.any()


def test_leaving_a_hold_does_not_jump() -> None:
    """While joint states are stale the chunk's target runs ahead; on resume the command restarts
    at the measured pose and moves off by one filter step, not by the whole gap."""
    controller, robot = make()
    t = start_tracking(controller, robot, move=lambda i: np.array([0.04, 0.0, 0.0]) * i)
    for i in range(100):  # 1 s without joint states (the timeout is 0.1 s)
        t += DT
        controller.set_odom(t, robot.base)
        for side in ("left", "right"):
            controller.set_wrench(side, t, np.zeros(3), np.zeros(3))
        mode = controller.step(t).status.mode
        assert mode == HOLDING or i < 11
        if mode == TRACKING:
            robot.apply(controller.output, DT)
    measured = ee_poses(pinocchio_model(), robot.joints, robot.base)[0][:3, 3]
    t += DT
    robot.feed(t)
    out = controller.step(t)
    assert out.status.mode == TRACKING
    gap = np.linalg.norm(controller._positions[0] - measured)
    assert gap > 0.1  # the chunk ran 20 cm ahead during the hold
    step = np.linalg.norm(out.target_positions[0] - measured)
    assert step == pytest.approx(controller.filters[0].beta * gap, rel=1e-3)
    assert np.abs(out.velocity).max() < 0.6 * np.abs(controller.ik.v_max).max()


def test_fail_safe_holds_and_the_next_cycle_restarts_smoothly() -> None:
    controller, robot = make()
    t = start_tracking(controller, robot, move=lambda i: np.array([0.02, 0.0, 0.0]) * i)
    t = robot.run(t, 10, DT)
    out = controller.fail_safe(t, "internal error: test")
    assert out.status.mode == HOLDING and out.status.reason == "internal error: test" and not out.velocity.any()
    t = robot.run(t, 1, DT)
    assert controller.mode == TRACKING


def test_a_clock_jump_back_clears_the_histories_and_tracking_resumes() -> None:
    """A simulator reset rewinds sim time: old chunks and odometry must not block new ones."""
    controller, robot = make()
    t = start_tracking(controller, robot, t=50.0)
    robot.run(t, 10, DT)
    robot.force[0] = [0.0, 0.0, 200.0]
    robot.run(t + 0.1, 1, DT)
    assert controller.guard.latched
    robot.force[0] = 0.0
    robot.feed(1.0)  # the odometry of the new episode is older than the history: ignored so far
    out = controller.step(1.0)
    assert out.status.mode == IDLE and "clock jumped back" in out.status.reason
    assert controller.guard.latched  # safety state survives the reset
    assert not out.command_valid  # the new episode's grippers are not the old episode's
    controller.reset_guard()
    start_tracking(controller, robot, t=1.01)
    assert controller.output.command_valid


def test_odometry_of_the_new_episode_that_came_before_the_jump_anchors_its_first_chunk() -> None:
    """`mof sim` resets the simulator; its new odometry (t = 0.50 … 0.55) reaches the controller
    before the cycle that notices the clock going back (at 0.56). Those readings were refused as
    out of order, the history restarted at 0.56, and the policy's first chunk, planned on the
    reading of 0.52, was refused ("no odometry at t=0.52"): a replan period of holding, then a
    jump. They are kept and replayed into the new history."""
    controller, robot = make()
    t = start_tracking(controller, robot, t=20.0)
    robot.run(t, 5, DT)
    robot.base = planar_pose(0.3, -0.1, 0.2)  # the new episode's base pose
    for stamp in np.round(np.arange(0.50, 0.555, 0.01), 2):
        controller.set_odom(float(stamp), robot.base)
    robot.feed(0.56)
    assert controller.step(0.56).status.mode == IDLE  # the jump is noticed here
    assert controller.odom.latest_time == pytest.approx(0.56)
    left, right = ee_poses(pinocchio_model(), home_positions())
    assert controller.submit_chunk(chunk_from_poses(0.52, lambda i: (left, right)), 0.56) == ""
    robot.feed(0.57)
    out = controller.step(0.57)
    assert out.status.mode == TRACKING, out.status.reason
    np.testing.assert_allclose(controller.queue.positions[0, 0], (robot.base @ left)[:3, 3], atol=1e-9)
    # a reading of the old episode delivered late (after the rewind was noticed) is superseded by
    # the next reading on the clock, instead of holding the robot "18 s in the future" for good
    controller.set_odom(19.0, robot.base)
    robot.feed(0.58)
    out = controller.step(0.58)
    assert out.status.mode == TRACKING, out.status.reason
    assert controller.odom.latest_time == pytest.approx(0.58)


def test_a_chunk_ahead_of_a_clock_that_has_not_started_is_judged_by_the_first_cycle() -> None:
    """`mof sim`: the policy plans its first chunk (stamped 0.54 on the simulator's clock) before
    controller_node has its first /clock, whose sim clock reads 0 until then. The chunk was
    refused, "chunk stamped 0.540 s in the future", and the robot held until the next chunk. The
    first cycle, on the clock that has started, judges it instead."""
    controller, robot = make()
    assert controller.submit_chunk(home_chunk(0.54), 0.0) == ""
    robot.feed(0.52)
    controller.step(0.52)
    t = robot.run(0.52, 3, DT)
    assert controller.mode == TRACKING, controller.output.status.reason
    # a chunk too far ahead of the started clock is still refused, at that first cycle
    late, robot = make()
    assert late.submit_chunk(home_chunk(t + 0.6), 0.0) == ""
    robot.feed(t)
    out = late.step(t)
    assert out.status.mode == HOLDING and "0.600 s in the future" in out.status.reason, out.status.reason
    # and one that is malformed is refused at once
    far = home_chunk(0.54, move=lambda i: np.array([10.0, 0.0, 0.0]))
    assert "max_target_distance_m" in make()[0].submit_chunk(far, 0.0)


def test_the_new_episodes_first_chunk_before_the_cycle_that_notices_the_rewind_is_accepted() -> None:
    """After a reset the node's clock reads the new episode's time (0.56) while its last cycle
    was at 20.05, and the policy's first chunk of the episode (0.55) can be handled before the
    next cycle (the node stalled while the simulator ran on). It was refused "out-of-order chunk:
    stamp 0.550 is not newer than the last accepted 20.000" (a replan period of holding): the
    chunk's clock starts the new episode at once."""
    controller, robot = make()
    t = start_tracking(controller, robot, t=20.0)
    robot.base = planar_pose(0.3, -0.1, 0.2)  # the new episode's base pose
    assert t > 20.0 and controller.submit_chunk(home_chunk(0.55), 0.56) == ""
    robot.feed(0.56)
    out = controller.step(0.57)
    assert out.status.mode == IDLE and "clock jumped back to 0.560" in out.status.reason
    robot.run(0.57, 2, DT)
    assert controller.mode == TRACKING, controller.output.status.reason
    left = ee_poses(pinocchio_model(), home_positions())[0]
    np.testing.assert_allclose(controller.queue.positions[0, 0], (robot.base @ left)[:3, 3], atol=1e-9)


def test_leftovers_from_before_a_rewind_are_dropped_and_a_future_stamp_otherwise_still_holds() -> None:
    """A wrench, a chunk, joint states and odometry sent before a reset and delivered after the
    clock went back are leftovers (dropped, counted), not "stamped 19.4 s in the future" holds;
    a future stamp the rewind does not explain is refused and holds as ever."""
    controller, robot = make()
    t = start_tracking(controller, robot, t=20.0)
    robot.run(t, 5, DT)
    old = t + 5 * DT
    assert controller.from_before_rewind("right_wrench", old + DT, 0.56)  # the clock went back: noticed here
    assert controller.from_before_rewind("chunk", old, 0.56)
    assert controller.from_before_rewind("joint_states", old + DT, 0.56)
    assert controller.from_before_rewind("odom", old + DT, 0.56)
    assert controller.leftovers.dropped == {"right_wrench": 1, "chunk": 1, "joint_states": 1, "odom": 1}
    # messages on the new clock are used
    assert not controller.from_before_rewind("right_wrench", 0.56, 0.56)
    robot.feed(0.56)
    assert "clock jumped back" in controller.step(0.56).status.reason
    assert controller.submit_chunk(home_chunk(0.56), 0.56) == ""
    robot.run(0.56, 3, DT)
    assert controller.mode == TRACKING, controller.output.status.reason
    # the wrench stream caught up: a stamp 5 s ahead now is a fault, refused and holding
    assert not controller.from_before_rewind("right_wrench", 5.6, 0.6)
    controller.set_wrench("right", 5.6, np.zeros(3), np.zeros(3))
    out = controller.step(0.6)
    assert out.status.mode == HOLDING and "right wrench is stamped 5.000 s in the future" in out.status.reason
    # so is a chunk stamped beyond the old clock, right after another rewind
    robot.run(0.6, 3, DT)
    assert controller.mode == TRACKING, controller.output.status.reason
    assert not controller.from_before_rewind("chunk", 30.0, 0.1)
    assert "in the future" in controller.submit_chunk(home_chunk(30.0), 0.1)
    # and, without a rewind, any future stamp
    fresh, robot = make()
    t = start_tracking(fresh, robot)
    assert not fresh.from_before_rewind("left_wrench", t + 3.0, t)
    assert fresh.leftovers.total == 0


def test_wrench_filter_slows_the_admittance_but_keeps_its_offset() -> None:
    adm = dataclasses.replace(ControllerConfig().admittance, wrench_filter_hz=2.0)
    filtered, robot_f = make(dataclasses.replace(ControllerConfig(), admittance=adm))
    raw, robot_r = make()
    offsets = {}
    for name, (controller, robot) in {"filtered": (filtered, robot_f), "raw": (raw, robot_r)}.items():
        t = start_tracking(controller, robot)
        robot.force[0] = [0.0, 0.0, 9.0]
        robot.run(t, 5, DT)
        early = controller.admittance[0].translation.copy()
        robot.run(t + 5 * DT, 300, DT)
        offsets[name] = (early, controller.admittance[0].translation.copy())
    # after 50 ms the raw admittance is nearly settled, the 2 Hz-filtered one far from it
    assert offsets["raw"][0][2] > 0.8 * 9.0 / 300.0
    assert offsets["filtered"][0][2] < 0.5 * offsets["raw"][0][2]
    # a constant wrench passes the filter: both settle at F/K
    np.testing.assert_allclose(offsets["filtered"][1], offsets["raw"][1], atol=1e-5)
    assert offsets["raw"][1][2] == pytest.approx(9.0 / 300.0, rel=1e-3)
