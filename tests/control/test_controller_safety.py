"""Hardening of the ROS-free controller (issue "Hardening", items 1, 2, 3 and 6): short wrench
spikes latch the guard, an odometry jump holds, joint and base accelerations are bounded, nearly
parallel rotation columns are refused, and duplicates / small future stamps are handled
consistently. All counted in cycles of the kinematic RB-Y1, never timed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mof_core.action_space import ActionLayout
from mof_core.control.config import ControllerConfig
from mof_core.control.controller import HOLDING, LATCHED, TRACKING
from tests.control.helpers import (
    STATE_JOINTS,
    ee_poses,
    home_positions,
    pinocchio_model,
    planar_pose,
    translated,
)
from tests.control.test_controller import DT, home_chunk, make, start_tracking


# ------------------------------------------------------------------ 1. short wrench spikes
@pytest.mark.parametrize("offset_ms", range(10))
def test_every_single_sample_spike_at_1khz_latches_within_the_cycle(offset_ms: int) -> None:
    """A 1 kHz sensor: one 500 N sample between 0 N samples, at each of the 10 positions inside
    a 10 ms cycle. The cycle after it must latch, whatever came after the spike."""
    controller, robot = make()
    t = start_tracking(controller, robot, move=lambda i: np.array([0.02, 0.0, 0.0]) * i)
    controller.set_joint_state(t + DT, STATE_JOINTS, robot.joints)
    controller.set_odom(t + DT, robot.base)
    for ms in range(1, 11):
        stamp = t + ms * 1e-3
        force = np.array([0.0, 0.0, 500.0]) if ms - 1 == offset_ms else np.zeros(3)
        controller.set_wrench("right", stamp, force, np.zeros(3))
        controller.set_wrench("left", stamp, np.zeros(3), np.zeros(3))
    out = controller.step(t + DT)
    assert out.status.mode == LATCHED and out.status.guard_side == "right", out.status.reason
    assert not out.velocity.any()
    np.testing.assert_allclose(out.status.guard_wrench[:3], [0.0, 0.0, 500.0])


# ------------------------------------------------------------------------- 2. odometry jump
@pytest.mark.parametrize("jump", [0.5, 1000.0])
def test_an_odometry_jump_holds_in_the_cycle_that_sees_it(jump: float) -> None:
    controller, robot = make()
    t = start_tracking(controller, robot, move=lambda i: np.array([0.02, 0.0, 0.0]) * i)
    t = robot.run(t, 10, DT)
    robot.base = robot.base @ planar_pose(jump, 0.0, 0.0)  # relocalization / driver restart
    t += DT
    robot.feed(t)
    out = controller.step(t)
    assert out.status.mode == HOLDING and "odometry jumped" in out.status.reason, out.status.reason
    assert not out.velocity.any()
    # It keeps holding on the new odometry: the queued targets were anchored in the old one.
    for _ in range(20):
        t += DT
        robot.feed(t)
        out = controller.step(t)
        assert out.status.mode == HOLDING and "odometry jumped" in out.status.reason
    # A chunk stamped before the jump is refused; one stamped after it anchors in the new odometry.
    assert "before the odometry jump" in controller.submit_chunk(home_chunk(t - 0.3), t)
    base_at_stamp = robot.base.copy()
    assert controller.submit_chunk(home_chunk(t), t) == ""
    right_home = ee_poses(pinocchio_model(), home_positions())[1]
    np.testing.assert_allclose(controller.queue.positions[0, 1], (base_at_stamp @ right_home)[:3, 3], atol=1e-6)
    t = robot.run(t, 3, DT)
    assert controller.mode == TRACKING


def test_driving_at_top_speed_is_not_a_jump() -> None:
    """The base at its wheels' top speed, and a dropped odometry message, stay under the bound."""
    controller, robot = make()
    t = start_tracking(controller, robot)
    v_top = controller.ik.drive.wheel_radius * controller.ik.wheel_v_max.max()
    for i in range(50):
        t += DT
        robot.base = robot.base @ planar_pose(v_top * DT, 0.0, 0.01)
        if i % 7 == 3:  # every 7th reading lost: the next one has moved two cycles' worth
            continue
        robot.feed(t)
        assert "jumped" not in controller.step(t).status.reason


# ---------------------------------------------------------------------- 3. acceleration limits
@pytest.mark.parametrize("step", [np.array([0.05, 0.0, 0.0]), np.array([0.0, 0.3, 0.0])])
def test_a_target_step_ramps_the_joint_velocities(step: np.ndarray) -> None:
    """A chunk whose target steps 5 cm / 0.3 m: no joint velocity changes by more than
    a_max·dt in one cycle, and no base velocity either."""
    controller, robot = make()
    t = start_tracking(controller, robot)
    t = robot.run(t, 20, DT)
    assert controller.submit_chunk(home_chunk(t, move=lambda i: step), t) == ""
    ik = controller.ik
    limits = np.concatenate([ik.base_acceleration_limits, ik.joint_acceleration_limits]) * DT
    previous = np.zeros_like(limits)
    worst = 0.0
    moved = 0.0
    braked_at_limit = 0
    for _ in range(150):
        t = robot.run(t, 1, DT)
        assert controller.mode == TRACKING
        u = controller.last_ik.velocity  # type: ignore[union-attr]
        ratio = np.abs(u - previous) / limits
        # A joint position limit wins over the acceleration limit (its bound shrinks by
        # position_limit_gain per cycle): exempt a variable that sits on its position/velocity box.
        x = u * DT
        pinned = np.isclose(x, ik.box_upper, atol=1e-9) | np.isclose(x, ik.box_lower, atol=1e-9)
        braked_at_limit += int(np.any(pinned & (ratio > 1.0 + 1e-6)))
        worst = max(worst, float(ratio[~pinned].max()))
        moved = max(moved, float(np.abs(u).max()))
        previous = u.copy()
    assert worst <= 1.0 + 1e-6, worst
    assert braked_at_limit <= 5
    assert moved > 0.1  # it does move toward the target


def test_near_parallel_rotation_columns_are_refused() -> None:
    controller, robot = make()
    t = start_tracking(controller, robot)
    chunk = home_chunk(t + DT)
    layout = ActionLayout.bimanual()
    actions = np.array(chunk.actions, dtype=np.float32).reshape(chunk.horizon, chunk.action_dim)
    arm = layout.arm("left")
    actions[:, arm.rot_col2] = actions[:, arm.rot_col1] + np.float32(1e-6) * np.array([0, 0, 1], np.float32)
    reason = controller.submit_chunk(dataclasses.replace(chunk, actions=actions), t + DT)
    assert "nearly parallel" in reason, reason
    t = robot.run(t, 1, DT)
    assert controller.mode == HOLDING


# ---------------------------------------------------- 6. duplicates and small future stamps
def test_a_chunk_sent_twice_is_ignored_and_tracking_goes_on() -> None:
    controller, robot = make()
    t = start_tracking(controller, robot, move=lambda i: np.array([0.02, 0.0, 0.0]) * i)
    chunk = home_chunk(t, move=lambda i: np.array([0.02, 0.0, 0.0]) * i)
    assert controller.submit_chunk(chunk, t) == ""
    t = robot.run(t, 2, DT)
    assert controller.submit_chunk(chunk, t) == ""  # the same message again (a DDS redelivery)
    t = robot.run(t, 1, DT)
    assert controller.mode == TRACKING
    # Same stamp, different content: a real out-of-order chunk, refused.
    other = home_chunk(chunk.stamp, move=lambda i: np.array([0.03, 0.0, 0.0]) * i)
    assert "out-of-order" in controller.submit_chunk(other, t)


def test_a_chunk_stamped_within_the_future_tolerance_is_accepted() -> None:
    controller, robot = make()
    t = start_tracking(controller, robot)
    tol = controller.config.scheduler.future_tolerance_s
    assert controller.submit_chunk(home_chunk(t + 0.4), t) == ""
    t = robot.run(t, 1, DT)
    assert controller.mode == TRACKING
    assert "in the future" in controller.submit_chunk(home_chunk(t + tol + 0.1), t)


@pytest.mark.parametrize("source", ["joints", "odom", "left"])
def test_sensor_stamps_slightly_ahead_are_fresh_far_ahead_are_refused(source: str) -> None:
    controller, robot = make()
    t = start_tracking(controller, robot, move=lambda i: np.array([0.02, 0.0, 0.0]) * i)
    t = robot.run(t, 5, DT)
    ahead: dict[str, float] = {"joints": 0.0, "odom": 0.0, "left": 0.0}

    def feed(t: float, skew: float) -> None:
        ahead[source] = skew
        controller.set_joint_state(t + ahead["joints"], STATE_JOINTS, robot.joints)
        controller.set_odom(t + ahead["odom"], robot.base)
        controller.set_wrench("left", t + ahead["left"], np.zeros(3), np.zeros(3))
        controller.set_wrench("right", t, np.zeros(3), np.zeros(3))

    for _ in range(5):
        t += DT
        feed(t, 0.134)
        out = controller.step(t)
        assert out.status.mode == TRACKING, out.status.reason
        robot.apply(out, DT)
    controller.reset_time()  # forget the stamps ahead so the next ones are not out of order
    t += DT
    robot.feed(t)
    controller.step(t)
    t += DT
    feed(t, 0.9)
    out = controller.step(t)
    assert out.status.mode != TRACKING and "in the future" in out.status.reason, out.status.reason


def test_the_tolerances_are_config_values() -> None:
    cfg = ControllerConfig()
    assert cfg.scheduler.future_tolerance_s == 0.5
    with pytest.raises(ValueError, match=r"ik\.arm_acceleration_limit"):
        dataclasses.replace(cfg.ik, arm_acceleration_limit=0.0)
    with pytest.raises(ValueError, match=r"scheduler\.min_rotation_column_sine"):
        dataclasses.replace(cfg.scheduler, min_rotation_column_sine=1.5)
    _ = translated  # helpers shared with test_controller
