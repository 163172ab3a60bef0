"""The base drives: hand targets moving 0.35 m ahead, as the scripted drive moves them, are reached
mostly by base travel, not by the torso and arms reaching (issue 11).

Kinematic: the controller's commanded velocities are integrated on the Pinocchio model (the QP's
own model of the robot, base included through the drive matrix S), so the test isolates the QP's
formulation from the simulator's servos and contacts. With the paper's base weight 5000 applied
to the per-cycle displacement (pink's FrameTask convention) the base covered 0.001 m of the
0.35 m and the torso leaned to its 0.15 m bound; weighed as the paper's velocity-space objective
weighs it (5000·dt on the displacement), 0.27 m.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from mof_core import robot_model as rm
from mof_core.action_space import ActionLayout
from mof_core.control.chunk import ActionChunkData
from mof_core.control.config import DEFAULT_YAML, SIM_YAML, ControllerConfig
from mof_core.control.controller import REQUIRED_JOINTS, TRACKING, WholeBodyController

DRIVE_M = 0.35
DRIVE_S = 3.0
START_S = 0.5
END_S = 6.0
HORIZON, ACTION_DT, REPLAN = 16, 0.2, 1.6


def _min_jerk(tau: float) -> float:
    tau = float(np.clip(tau, 0.0, 1.0))
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


def test_hand_targets_ahead_are_reached_by_driving_the_base() -> None:
    config = ControllerConfig.from_yaml(DEFAULT_YAML, SIM_YAML)
    assert config.ik.base_translation_weight == 5000.0  # the paper's number stays in the YAML
    model = rm.build_pinocchio_model()
    controller = WholeBodyController(config, model)
    q = pin.neutral(model)
    for name in rm.ACTUATED_JOINTS:
        q[model.joints[model.getJointId(name)].idx_q] = rm.HOME_POSITIONS[name]
    names = list(REQUIRED_JOINTS) + list(rm.WHEEL_JOINTS)
    idx_q = [model.joints[model.getJointId(n)].idx_q for n in names]
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    frames = {s: model.getFrameId(rm.EE_FRAMES[s].name) for s in ("left", "right")}
    home = {s: data.oMf[frames[s]].homogeneous.copy() for s in frames}
    layout = ActionLayout.bimanual()

    def odom(q: np.ndarray) -> np.ndarray:
        pose = np.eye(4)
        pose[:3, 3] = q[:3]
        pose[:3, :3] = pin.Quaternion(q[3:7]).toRotationMatrix()
        return pose

    def target(t: float, side: str) -> np.ndarray:
        # The scripted drive: the hands keep their pose relative to a base driving D·s(τ) ahead.
        pose = home[side].copy()
        pose[0, 3] += DRIVE_M * _min_jerk((t - START_S) / DRIVE_S)
        return pose

    dt = config.dt
    worst_torso = 0.0
    for cycle in range(round(END_S / dt)):
        t = cycle * dt
        controller.set_joint_state(t, names, q[idx_q])
        controller.set_odom(t, odom(q))
        for side in ("left", "right"):
            controller.set_wrench(side, t, np.zeros(3), np.zeros(3))
        if cycle % round(REPLAN / dt) == 0:
            base_inv = np.linalg.inv(odom(q))
            rows = np.zeros((HORIZON, layout.dim))
            for i in range(HORIZON):
                for side in ("left", "right"):
                    pose, arm = base_inv @ target(t + i * ACTION_DT, side), layout.arm(side)
                    rows[i, arm.position], rows[i, arm.rot_col1], rows[i, arm.rot_col2] = pose[:3, 3], pose[:3, 0], pose[:3, 1]
            chunk = ActionChunkData(round(t * 1e9), ACTION_DT, rows.astype(np.float32), layout.channel_names)
            assert controller.submit_chunk(chunk, t) == ""
        out = controller.step(t)
        assert out.status.mode == TRACKING, out.status.reason
        assert controller.last_ik is not None
        q = pin.integrate(model, q, controller.ik.S @ controller.last_ik.velocity * dt)
        offset = controller.ik.torso_base_offset() - controller.ik.torso_reference
        worst_torso = max(worst_torso, float(np.abs(offset).max()))
    pin.framesForwardKinematics(model, data, q)
    for side in ("left", "right"):
        error = np.linalg.norm(data.oMf[frames[side]].translation - target(END_S, side)[:3, 3])
        assert error < 0.01, f"{side} hand {error:.4f} m from its target"
    base_travel = float(q[0])
    assert base_travel >= 0.6 * DRIVE_M, f"the base drove {base_travel:.3f} m of the {DRIVE_M} m the hands moved"
    # The torso-base bound holds (linearized: a cycle may creep out by a fraction of a mm) and the
    # torso barely leaned: the base did the travelling.
    assert worst_torso <= config.ik.torso_base_limit_x_m + 1e-3
    assert worst_torso < 0.05, f"the torso leaned {worst_torso:.3f} m from its nominal offset"
