"""sim_bridge.actuation: command validation, joint velocity tracking, limits, the stale-command
hold, grippers and the differential-drive base, on the real MuJoCo model."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mof_core import robot_model as rm
from mof_core.control.base_drive import DifferentialDrive
from sim_bridge.actuation import N_VELOCITY, JointCommand

NAMES = list(rm.COMMAND_JOINTS)


def _velocity(**joints: float) -> np.ndarray:
    v = np.zeros(N_VELOCITY)
    for name, value in joints.items():
        v[NAMES.index(name)] = value
    return v


def test_from_message_maps_names_in_any_order() -> None:
    rng = np.random.default_rng(0)
    velocity = rng.uniform(-1, 1, len(NAMES))
    position = rng.uniform(0, 1, len(NAMES))
    order = rng.permutation(len(NAMES))
    cmd = JointCommand.from_message([NAMES[i] for i in order], velocity[order], position[order])
    assert np.allclose(cmd.velocity, velocity[:N_VELOCITY])
    assert np.allclose(cmd.gripper, position[-2:])


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda n, v, p: (n[:-1], v[:-1], p[:-1]), "names"),
        (lambda n, v, p: ([*n[:-1], "tail"], v, p), "lacks"),
        (lambda n, v, p: ([*n[:-1], n[0]], v, p), "duplicate"),
        (lambda n, v, p: (n, v[:-1], p), "velocities"),
        (lambda n, v, p: (n, [float("nan"), *v[1:]], p), "not finite"),
        (lambda n, v, p: (n, v, [*p[:-1], 1.5]), r"\[0, 1\]"),
        (lambda n, v, p: (n, v, [*p[:-1], float("inf")]), "finite"),
    ],
)
def test_bad_commands_are_refused(edit, match) -> None:  # type: ignore[no-untyped-def]
    names, velocity, position = edit(list(NAMES), [0.0] * len(NAMES), [0.0] * len(NAMES))
    with pytest.raises(ValueError, match=match):
        JointCommand.from_message(names, velocity, position)


def test_joint_velocity_is_tracked_and_clipped(make_env) -> None:
    env = make_env("lift_tray")
    env.reset(0)
    q = env.observation(images=False)["joint_pos"]
    i_head, i_elbow = rm.ACTUATED_JOINTS.index("head_0"), rm.ACTUATED_JOINTS.index("right_arm_3")
    for _ in range(5):  # 0.5 s, refreshed like the controller does
        env.step(JointCommand(_velocity(head_0=0.6, right_arm_3=10.0), np.zeros(2)), 0.1)
    moved = env.observation(images=False)["joint_pos"] - q
    assert moved[i_head] == pytest.approx(0.3, abs=0.04)
    # 10 rad/s is clipped to the joint's limit (π rad/s); position tracking lags a little.
    assert 0.8 * 0.5 * rm.JOINT_VELOCITY_LIMITS["right_arm_3"] < moved[i_elbow] < 0.5 * rm.JOINT_VELOCITY_LIMITS["right_arm_3"] + 0.02
    others = np.delete(moved, [i_head, i_elbow])
    assert np.abs(others).max() < 0.03


def test_stale_command_holds_still(make_env) -> None:
    env = make_env("lift_tray")
    env.reset(0)
    i_head = rm.ACTUATED_JOINTS.index("head_0")
    env.step(JointCommand(_velocity(head_0=0.3), np.zeros(2)), 0.1)
    env.step(None, 0.3)  # no new command: after the timeout the joints hold
    before = env.observation(images=False)["joint_pos"][i_head]
    env.step(None, 1.0)
    assert abs(env.observation(images=False)["joint_pos"][i_head] - before) < 0.005


def test_grippers_close_and_open(make_env) -> None:
    env = make_env("lift_tray")
    env.reset(0)
    assert np.all(env.observation(images=False)["gripper"] < 0.05)
    for _ in range(8):
        env.step(JointCommand(np.zeros(N_VELOCITY), np.array([1.0, 0.0])), 0.1)
    left, right = env.observation(images=False)["gripper"]
    assert left > 0.95 and right < 0.05


def test_base_drives_and_turns_with_wheel_velocities(make_env) -> None:
    env = make_env("serving")  # mobile task: nothing in the way for the first metres
    env.reset(0)
    start = env.base_pose()
    grip = np.array(env.task.initial_gripper)
    right, left = DifferentialDrive.rby1().wheel_velocities(-0.2, 0.0)  # drive backwards, away from the table
    for _ in range(3):
        env.step(JointCommand(_velocity(right_wheel=right, left_wheel=left), grip), 0.1)
    # The wheel drivers ramp at 3.14 rad/s²: after 0.3 s the wheels turn at ~0.94 rad/s, not 2.
    wheel_dofs = [env.model.joint(j).dofadr[0] for j in rm.WHEEL_JOINTS]
    assert np.allclose(env.data.qvel[wheel_dofs], 0.3 * 3.14, atol=0.05)
    for _ in range(20):
        env.step(JointCommand(_velocity(right_wheel=right, left_wheel=left), grip), 0.1)
    moved = np.linalg.inv(start) @ env.base_pose()
    ramp_loss = 0.5 * 0.2 * (2.0 / 3.14)  # distance lost while accelerating to 2 rad/s
    assert moved[0, 3] == pytest.approx(-(0.2 * 2.3 - ramp_loss), rel=0.1)
    assert abs(moved[1, 3]) < 0.03
    assert env.base_twist()[0] == pytest.approx(-0.2, abs=0.02)
    right, left = DifferentialDrive.rby1().wheel_velocities(0.0, 0.5)
    yaw0 = np.arctan2(env.base_pose()[1, 0], env.base_pose()[0, 0])
    for _ in range(25):
        env.step(JointCommand(_velocity(right_wheel=right, left_wheel=left), grip), 0.1)
    yaw1 = np.arctan2(env.base_pose()[1, 0], env.base_pose()[0, 0])
    # Counter-clockwise, close to the command (turning on soft contacts loses ~15 %, docs/sim.md).
    assert env.base_twist()[5] == pytest.approx(0.5, rel=0.25)
    assert 0.4 < yaw1 - yaw0 < 1.25


def _reference_step(act, data, command: JointCommand, stale: bool, h: float) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """One step of the module doc's law, written out from the command alone (no derived state):
    (ctrl, qfrc_applied) expected after `apply`, from the actuation's state before it."""
    g = act.gains
    v = np.zeros(N_VELOCITY) if stale else np.clip(command.velocity, -act.v_max, act.v_max)
    n_arm = len(act.arm_act)
    q = data.qpos[act.arm_qpos]
    unclipped = np.clip(act.q_ref + h * v[:n_arm], q - g.max_lead, q + g.max_lead)
    q_ref = np.clip(unclipped, act.arm_ctrl_lo, act.arm_ctrl_hi)
    ctrl = data.ctrl.copy()
    ctrl[act.arm_act] = q_ref
    qfrc = np.zeros_like(data.qfrc_applied)
    qfrc[act.arm_dof] = data.qfrc_bias[act.arm_dof] + act.arm_ff * v[:n_arm] * (q_ref == unclipped)
    ctrl[act.wheel_act] = act.wheel_ref + np.clip(v[n_arm:] - act.wheel_ref, -g.wheel_acceleration * h, g.wheel_acceleration * h)
    for k, (a, qadr, dof, q_open) in enumerate(zip(act.grip_act, act.grip_qpos, act.grip_dof, act.grip_open)):
        goal = q_open * (1.0 - command.gripper[k])
        r = act.grip_ref[k] + np.clip(goal - act.grip_ref[k], -g.gripper_speed * h, g.gripper_speed * h)
        ctrl[a] = np.clip(g.gripper_kp * (r - data.qpos[qadr]) - g.gripper_kd * data.qvel[dof], -g.gripper_force, g.gripper_force)
    return ctrl, qfrc


def test_each_step_follows_the_law_from_the_command_alone(make_env) -> None:
    """`apply` derives what depends on the command once per command: every step must still be
    the module doc's law (fresh and stale commands, clipped velocities, moving grippers), and a
    command's arrays changed after it was given change nothing (a command is a message)."""
    env = make_env("lift_tray")
    env.reset(3)
    act, data, h = env.actuation, env.data, env.timestep
    rng = np.random.default_rng(4)
    for trial in range(6):
        velocity = rng.uniform(-6.0, 6.0, N_VELOCITY)  # beyond some joints' limits too
        command = JointCommand(velocity, rng.uniform(0.0, 1.0, 2))
        given = JointCommand(command.velocity.copy(), command.gripper.copy())
        env.set_command(given)
        given.velocity[:] = 0.0  # the caller reuses its buffer: the actuation keeps what it was given
        given.gripper[:] = 0.0
        n_steps = 200 if trial % 2 else 5  # odd trials run past the command timeout (stale after 0.25 s)
        for step in range(n_steps):
            stale = act._since_command + h > act.gains.command_timeout
            ctrl, qfrc = _reference_step(act, data, command, stale, h)
            act.apply(data, h)
            np.testing.assert_allclose(data.ctrl, ctrl, rtol=0, atol=1e-12, err_msg=f"trial {trial} step {step}")
            np.testing.assert_allclose(data.qfrc_applied, qfrc, rtol=0, atol=1e-9, err_msg=f"trial {trial} step {step}")
            mujoco.mj_step(env.model, data)
        assert stale == bool(trial % 2)
