"""Latency compensation: the command history's sums, and the controller carrying stale readings
forward to the present of a robot that integrates its commands exactly."""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np
import pytest

from mof_core import robot_model as rm
from mof_core.control.config import ControllerConfig
from mof_core.control.controller import TRACKING, WholeBodyController
from mof_core.control.latency import CommandHistory
from tests.control.helpers import (
    STATE_JOINTS,
    KinematicRobot,
    chunk_from_poses,
    ee_poses,
    home_positions,
    pinocchio_model,
    translated,
)

DT = 0.01


def test_the_history_sums_the_commands_a_reading_does_not_show_yet() -> None:
    rng = np.random.default_rng(0)
    history = CommandHistory(3, DT, max_age=0.1)
    times = np.arange(20) * DT
    commands = rng.normal(size=(20, 3))
    for t, v in zip(times, commands):
        history.append(float(t), v, np.zeros(3))
    now = 0.2
    # a reading stamped 0.15 misses the commands of 0.15, 0.16, …, 0.19
    np.testing.assert_allclose(history.joint_motion(0.15, now), commands[15:20].sum(axis=0) * DT, atol=1e-15)
    assert not history.joint_motion(now, now).any()  # lockstep: nothing to carry forward
    # a command takes 20 ms to reach the robot: those of 0.13 and 0.14 are not in the reading either
    late = CommandHistory(3, DT, max_age=0.1, command_latency=0.02)
    for t, v in zip(times, commands):
        late.append(float(t), v, np.zeros(3))
    np.testing.assert_allclose(late.joint_motion(0.15, now), commands[13:20].sum(axis=0) * DT, atol=1e-15)
    # older commands than max_age (+ the latency) are gone from the ring
    assert history.joint_motion(-1.0, now).shape == (3,)
    np.testing.assert_allclose(history.joint_motion(-1.0, now), commands[-len(history._times):].sum(axis=0) * DT)
    history.clear()
    assert not history.joint_motion(0.0, now).any()


def test_the_base_motion_follows_the_arc_of_a_constant_twist() -> None:
    history = CommandHistory(1, DT, max_age=0.5)
    v, w, yaw0 = 0.3, 0.8, 0.4
    for k in range(50):
        history.append(k * DT, np.zeros(1), np.array([v, 0.0, w]))
    dp, dyaw = history.base_motion(0.0, 0.5, yaw0)
    T = 0.5
    exact = (v / w) * np.array([math.sin(yaw0 + w * T) - math.sin(yaw0), math.cos(yaw0) - math.cos(yaw0 + w * T)])
    assert dyaw == pytest.approx(w * T)
    # explicit Euler: O(v ω Δt T) from the exact arc, far below the 15 cm travelled
    assert np.linalg.norm(dp - exact) < v * w * DT * T
    with pytest.raises(ValueError, match="dt"):
        CommandHistory(1, 0.0, 0.1)
    with pytest.raises(ValueError, match="command_latency"):
        CommandHistory(1, DT, 0.1, command_latency=-1.0)


class DelayedRobot(KinematicRobot):
    """A kinematic robot whose readings reach the controller ``delay`` cycles late."""

    def __init__(self, controller: WholeBodyController, delay: int) -> None:
        super().__init__(controller)
        self.delay = delay
        self.readings: collections.deque[tuple[float, np.ndarray, np.ndarray]] = collections.deque()

    def feed(self, t: float) -> None:
        self.readings.append((t, self.joints.copy(), self.base.copy()))
        while len(self.readings) > self.delay + 1:
            self.readings.popleft()
        stamp, joints, base = self.readings[0]
        c = self.controller
        c.set_joint_state(stamp, STATE_JOINTS, joints)
        c.set_odom(stamp, base)
        for k, side in enumerate(("left", "right")):
            c.set_wrench(side, stamp, self.force[k], self.torque[k])


def _present_error(compensate: bool, delay: int = 5) -> tuple[float, float, float]:
    """Max |q_controller − q_true| over a reach that drives the base: joints, base position, left EE error."""
    base = ControllerConfig()
    config = dataclasses.replace(base, inputs=dataclasses.replace(base.inputs, latency_compensation=compensate))
    controller = WholeBodyController(config, pinocchio_model())
    robot = DelayedRobot(controller, delay)
    left, right = ee_poses(pinocchio_model(), home_positions())
    # both hands 40 cm forward over 3 s: the base drives, the torso and arms move
    chunk = chunk_from_poses(0.0, lambda i: (translated(left, [0.027 * i, 0.0, 0.0]), translated(right, [0.027 * i, 0.0, 0.0])))
    t = 0.0
    robot.feed(t)
    controller.step(t)
    assert controller.submit_chunk(chunk, t) == ""
    model = pinocchio_model()
    idx = [model.joints[model.getJointId(n)].idx_q for n in rm.ACTUATED_JOINTS]
    n = len(rm.ACTUATED_JOINTS)
    joint_error = base_error = ee_error = 0.0
    for cycle in range(300):
        t = (cycle + 1) * DT
        truth_joints, truth_base = robot.joints.copy(), robot.base.copy()
        robot.feed(t)
        out = controller.step(t)
        assert out.status.mode == TRACKING, out.status.reason
        if cycle > delay:
            joint_error = max(joint_error, float(np.abs(controller.q[idx] - truth_joints[:n]).max()))
            base_error = max(base_error, float(np.linalg.norm(controller.q[:2] - truth_base[:2, 3])))
            ee_error = max(ee_error, out.status.left_position_error)
        robot.apply(out, DT)
    assert np.linalg.norm(robot.base[:2, 3]) > 0.02  # the base did drive
    return joint_error, base_error, ee_error


def test_stale_readings_are_carried_forward_to_the_present() -> None:
    joints, base, _ = _present_error(compensate=True)
    # the joints integrate their commands exactly: the prediction is the present state
    assert joints < 1e-12
    # the base integrates the twist exactly (exp), the prediction by Euler steps
    assert base < 1e-6
    # without compensation the controller works on the state of 50 ms ago
    stale_joints, stale_base, _ = _present_error(compensate=False)
    assert stale_joints > 1e-3 and stale_base > 1e-4


def test_lockstep_readings_are_used_as_they_are() -> None:
    joints, base, _ = _present_error(compensate=True, delay=0)
    assert joints == 0.0 and base == 0.0


def test_the_configuration_is_validated() -> None:
    base = ControllerConfig()
    with pytest.raises(ValueError, match="command_latency_s"):
        dataclasses.replace(base.inputs, command_latency_s=-0.01)
    with pytest.raises(ValueError, match="latency_compensation"):
        dataclasses.replace(base.inputs, latency_compensation="yes")
    assert ControllerConfig.from_flat({**base.to_flat(), "inputs.command_latency_s": 0.02}).inputs.command_latency_s == 0.02


def _reference_joint_motion(history: CommandHistory, stamp: float, now: float) -> np.ndarray:
    """The sums as computed before `CommandHistory.pending` (every call searched the ring)."""
    return history._joints[history._since(stamp, now)].sum(axis=0) * history.dt


def _reference_base_motion(history: CommandHistory, stamp: float, now: float, yaw: float) -> tuple[np.ndarray, float]:
    dp = np.zeros(2)
    theta = yaw
    for k in history._since(stamp, now):
        vx, vy, w = history._base[k]
        c, s = math.cos(theta), math.sin(theta)
        dp[0] += (c * vx - s * vy) * history.dt
        dp[1] += (s * vx + c * vy) * history.dt
        theta += w * history.dt
    return dp, theta - yaw


@pytest.mark.parametrize("latency", [0.0, 0.02])
def test_the_fast_paths_give_the_searched_sums_bit_for_bit(latency: float) -> None:
    """`pending` False (a reading at least as new as every command: lockstep) skips the search;
    the base's loop runs on Python floats. Both equal the previous computation exactly."""
    rng = np.random.default_rng(7)
    history = CommandHistory(4, DT, max_age=0.1, command_latency=latency)
    t = 0.0
    skipped = searched = 0
    for n in range(600):
        if n % 150 == 149:
            history.clear()  # a rewind
            t = 0.0
        t += DT
        now = t + DT
        for stamp in (now, t, now - rng.uniform(0.0, 0.12), now + rng.uniform(0.0, 0.01), -math.inf):
            yaw = float(rng.uniform(-math.pi, math.pi))
            if history.pending(stamp, now):
                searched += 1
            else:
                skipped += 1
                assert history._since(stamp, now).size == 0
            joints = history.joint_motion(stamp, now)
            assert np.array_equal(joints, _reference_joint_motion(history, stamp, now))
            dp, dyaw = history.base_motion(stamp, now, yaw)
            ref_dp, ref_dyaw = _reference_base_motion(history, stamp, now, yaw)
            assert np.array_equal(dp, ref_dp) and dyaw == ref_dyaw
        history.append(t, rng.normal(size=4), rng.normal(size=3))
    assert skipped > 500 and searched > 500


def _searched_window(history: CommandHistory, stamp: float, now: float) -> np.ndarray:
    """The commands in [stamp − τ_c, now), oldest first, by a scan of the whole ring and a sort."""
    t = history._times
    idx = np.flatnonzero((t >= stamp - history.command_latency - 1e-9) & (t < now - 1e-9))
    return idx[np.argsort(t[idx], kind="stable")]


@pytest.mark.parametrize("latency", [0.0, 0.03])
def test_the_walk_from_the_newest_command_finds_the_searched_window(latency: float) -> None:
    """`_since` walks the ring back from the newest command while the commands are in time
    order; it must return the window a scan of the whole ring and a sort return, through ring
    wrap-arounds, rewinds (`clear`), and commands appended out of order (then it scans)."""
    rng = np.random.default_rng(11)
    history = CommandHistory(3, DT, max_age=0.05, command_latency=latency)
    t = 0.0
    walked = scanned = 0
    for n in range(900):
        if n % 200 == 199:
            history.clear()
            t = 0.0
        t += DT
        if n % 300 == 150:  # a late command, older than the newest: the ring is out of order
            history.append(t - 5.5 * DT, rng.normal(size=3), rng.normal(size=3))
        history.append(t, rng.normal(size=3), rng.normal(size=3))
        for stamp in (t, t - rng.uniform(0.0, 0.1), t + DT, t - 1.0):
            now = t + rng.choice([0.0, DT, 3 * DT])
            walked += history._ordered
            scanned += not history._ordered
            np.testing.assert_array_equal(history._since(stamp, now), _searched_window(history, stamp, now))
    assert walked > 1000 and scanned > 100
