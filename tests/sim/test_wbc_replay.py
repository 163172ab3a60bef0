"""The scripted lift_tray demonstration is executable by the whole-body controller: its recorded
5 Hz actions, sent as action chunks to mof_core.control's WholeBodyController (Pinocchio + daqp IK,
100 Hz) that drives the SimEnv through joint-velocity commands, lift the tray too.

The admittance is off here: with its default damping (7 N·s/m) its 100 Hz update is unstable
against a stiff grasp (see docs/sim.md), which trips the wrench guard."""

from __future__ import annotations

import dataclasses

import numpy as np

from mof_core import robot_model as rm
from mof_core.action_space import ActionLayout
from mof_core.control.chunk import ActionChunkData
from mof_core.control.config import ControllerConfig
from mof_core.control.controller import WholeBodyController
from sim_bridge.actuation import JointCommand
from sim_bridge.scripted import ACTION_DT, ScriptedDemo

HORIZON = 16
REPLAN_STEPS = 8


def _chunk(actions: np.ndarray, k: int, base: np.ndarray, stamp: float) -> ActionChunkData:
    """Actions k..k+H-1 (odometry frame) re-expressed in the base frame at ``stamp``."""
    layout = ActionLayout.bimanual()
    base_inv = np.linalg.inv(base)
    rows = []
    for i in range(HORIZON):
        a = actions[min(k + i, len(actions) - 1)].astype(float).copy()
        for side in ("left", "right"):
            arm = layout.arm(side)
            pose = np.eye(4)
            pose[:3, 3], pose[:3, 0], pose[:3, 1] = a[arm.position], a[arm.rot_col1], a[arm.rot_col2]
            pose[:3, 2] = np.cross(pose[:3, 0], pose[:3, 1])
            pose = base_inv @ pose
            a[arm.position], a[arm.rot_col1], a[arm.rot_col2] = pose[:3, 3], pose[:3, 0], pose[:3, 1]
        rows.append(a)
    return ActionChunkData(stamp, ACTION_DT, HORIZON, layout.dim, layout.channel_names, np.array(rows, np.float32).ravel())


def test_controller_replays_the_scripted_lift(make_env) -> None:
    env = make_env("lift_tray")
    seed = 3
    actions = ScriptedDemo(env).run(seed, images=False).arrays()["action"]
    env.reset(seed)
    config = ControllerConfig()
    config = dataclasses.replace(config, admittance=dataclasses.replace(config.admittance, enabled=False))
    controller = WholeBodyController(config=config, model=rm.build_pinocchio_model())

    def feed() -> None:
        names, position, _ = env.joint_state()
        controller.set_joint_state(env.time, names, position)
        controller.set_odom(env.time, env.base_pose())
        for side in ("left", "right"):
            force, torque = env.wrench.compute(env.data, side)
            controller.set_wrench(side, env.time, force, torque)

    t0 = env.time
    cycles_per_action = round(ACTION_DT / 0.01)
    for cycle in range(len(actions) * cycles_per_action + 100):
        feed()
        if cycle % (REPLAN_STEPS * cycles_per_action) == 0 and cycle // cycles_per_action < len(actions):
            k = round((env.time - t0) / ACTION_DT)
            assert controller.submit_chunk(_chunk(actions, k, env.base_pose(), env.time), env.time) == ""
        out = controller.step(env.time)
        env.step(JointCommand(out.velocity.copy(), out.gripper.copy()), duration=0.01)
    assert out.status.mode != "latched", out.status.reason
    assert env.success()
