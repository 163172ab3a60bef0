"""Closed loop in MuJoCo: the controller drives the simulated RB-Y1 (sim_bridge's SimEnv: position
actuators fed by integrated velocities, velocity-driven wheels) and the measured tool centres
track moving targets to within 5 mm; the joint and velocity limits hold throughout."""

from __future__ import annotations

import numpy as np
import pytest

from mof_core import robot_model as rm
from mof_core.control.controller import TRACKING, WholeBodyController
from sim_bridge.actuation import JointCommand
from sim_bridge.model import SimModelConfig
from sim_bridge.sim_env import SimEnv
from sim_bridge.tasks.base import Task
from tests.control.helpers import chunk_from_poses, pinocchio_model, translated

DT = 0.01


class EmptyScene(Task):
    """The robot alone on the floor."""

    name = "empty"
    fixed_base = False
    time_limit = 10.0
    objects = ()

    def build(self, spec) -> None:  # type: ignore[no-untyped-def]
        pass

    def randomize(self, model, data, rng) -> None:  # type: ignore[no-untyped-def]
        pass

    def success(self, model, data) -> bool:  # type: ignore[no-untyped-def]
        return False

    def phases(self, env):  # type: ignore[no-untyped-def]
        return []


def feed(controller: WholeBodyController, env: SimEnv) -> None:
    t = env.time
    names, position, _ = env.joint_state()
    controller.set_joint_state(t, names, position)
    controller.set_odom(t, env.base_pose())
    for side in ("left", "right"):
        f, tau = env.wrench.compute(env.data, side)
        controller.set_wrench(side, t, f, tau)


def forward_and_down(s: float, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The left hand forward, sideways and down along a line, the right one on an arc."""
    return (
        translated(left, np.array([0.04 * s, 0.02 * s, -0.03 * s])),
        translated(right, 0.08 * np.array([np.sin(s), -0.5 * np.sin(s), np.cos(s) - 1.0])),
    )


def arcs_apart(s: float, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both hands on mirrored arcs sideways and up: this drives both wrists (arm_5) into their
    joint limits, so the IK has to reshape the arms around them while tracking."""
    return (
        translated(left, 0.08 * np.array([0.0, np.sin(s), 1.0 - np.cos(s)])),
        translated(right, 0.08 * np.array([0.0, -np.sin(s), 1.0 - np.cos(s)])),
    )


@pytest.mark.parametrize(("path", "hits_limits"), [(forward_and_down, False), (arcs_apart, True)])
def test_tracks_moving_targets_in_mujoco_to_5_mm(path, hits_limits: bool) -> None:  # type: ignore[no-untyped-def]
    env = SimEnv(EmptyScene(), SimModelConfig(cameras=()))
    env.reset(seed=0)
    controller = WholeBodyController(model=pinocchio_model())
    ik = controller.ik
    left0, right0 = env.ee_pose_base("left"), env.ee_pose_base("right")
    feed(controller, env)
    chunk = chunk_from_poses(env.time, lambda i: path(0.2 * i, left0, right0), horizon=24)
    assert controller.submit_chunk(chunk, env.time) == ""
    v_max = np.array([rm.JOINT_VELOCITY_LIMITS[n] for n in rm.ACTUATED_JOINTS + rm.WHEEL_JOINTS])
    error_rows: list[list[float]] = []
    hand_speed: list[float] = []
    margin = np.inf
    previous = None
    for cycle in range(400):  # 4 s at 100 Hz, 5 physics steps per cycle
        feed(controller, env)
        out = controller.step(env.time)
        assert out.status.mode == TRACKING, out.status.reason
        assert np.all(np.abs(out.velocity) <= v_max + 1e-9)
        q = controller.q[ik.idx_q]
        margin = min(margin, float(np.minimum(q - ik.q_min, ik.q_max - q).min()))
        env.step(JointCommand(out.velocity.copy(), out.gripper.copy()), duration=DT)
        if previous is not None:
            hand_speed.append(float(np.linalg.norm(out.target_positions - previous, axis=1).max()) / DT)
        previous = out.target_positions.copy()
        if cycle >= 50:  # after the start from rest
            measured = [env.ee_pose_world(side)[:3, 3] for side in ("left", "right")]
            error_rows.append([float(np.linalg.norm(measured[k] - out.target_positions[k])) for k in range(2)])
    errors = np.array(error_rows)
    assert max(hand_speed) > 0.05  # the commanded targets really moved (m/s)
    assert errors.max() <= 5e-3, f"max tracking error {errors.max() * 1000:.2f} mm"
    assert margin > -1e-3  # measured joints within their limits in the physics
    assert (margin < 0.01) == hits_limits
