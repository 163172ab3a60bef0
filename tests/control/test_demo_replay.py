"""The shipped controller configuration executes a scripted lift_tray demonstration in MuJoCo: the
demo's actions, sent as a policy sends them (16-step chunks every 1.6 s, in the base frame at the
chunk's stamp), drive the simulated RB-Y1 through the controller to task success."""

from __future__ import annotations

import numpy as np

from mof_core.action_space import ActionLayout
from mof_core.control.chunk import ActionChunkData
from mof_core.control.config import DEFAULT_YAML, SIM_YAML, ControllerConfig
from mof_core.control.controller import TRACKING, WholeBodyController
from sim_bridge.actuation import JointCommand
from sim_bridge.model import SimModelConfig
from sim_bridge.scripted import ScriptedDemo
from sim_bridge.sim_env import SimEnv, invert_pose
from tests.control.helpers import pinocchio_model

LAYOUT = ActionLayout.bimanual()


def in_base_frame(actions: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Odometry-frame action rows (the episode store's) → the base frame of pose ``base``."""
    T = invert_pose(base)
    R, t = T[:3, :3], T[:3, 3]
    out = actions.copy()
    for side in ("left", "right"):
        arm = LAYOUT.arm(side)
        out[:, arm.position] = actions[:, arm.position] @ R.T + t
        out[:, arm.rot_col1] = actions[:, arm.rot_col1] @ R.T
        out[:, arm.rot_col2] = actions[:, arm.rot_col2] @ R.T
    return out


def test_scripted_lift_tray_demo_replays_to_success_through_the_controller() -> None:
    seed = 1
    env = SimEnv("lift_tray", SimModelConfig(cameras=()))
    demo = ScriptedDemo(env).run(seed, record=True, images=False)
    assert demo.success
    actions = demo.arrays()["action"].astype(float)
    env.reset(seed)  # the same scene again
    controller = WholeBodyController(ControllerConfig.from_yaml(DEFAULT_YAML, SIM_YAML), pinocchio_model())

    def feed() -> None:
        t = env.time
        names, position, _ = env.joint_state()
        controller.set_joint_state(t, names, position)
        controller.set_odom(t, env.base_pose())
        for side in ("left", "right"):
            force, torque = env.wrench.compute(env.data, side)
            controller.set_wrench(side, t, force, torque)

    next_chunk, k, modes = env.time, 0, set()
    end = env.time + 0.2 * len(actions) + 1.5
    while env.time < end:
        feed()
        if k < len(actions) and env.time >= next_chunk - 1e-9:
            rows = in_base_frame(actions[k : k + 16], env.base_pose())
            if len(rows) < 2:
                rows = np.vstack([rows, rows])
            chunk = ActionChunkData(env.time, 0.2, len(rows), LAYOUT.dim, LAYOUT.channel_names, rows.astype(np.float32).ravel())
            assert controller.submit_chunk(chunk, env.time) == ""
            k += 8
            next_chunk += 1.6
        out = controller.step(env.time)
        modes.add(out.status.mode)
        env.step(JointCommand(out.velocity.copy(), out.gripper.copy()), duration=0.01)
    assert modes == {TRACKING}, modes
    assert not controller.guard.latched
    assert env.success()
