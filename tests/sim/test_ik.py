"""sim_bridge.ik: the rotation logarithm, the pose error, and DLS convergence on the RB-Y1."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mof_core import robot_model as rm
from mof_core.rotation import axis_angle_to_matrix as rotation_exp
from mof_core.rotation import matrix_to_axis_angle as rotation_log
from sim_bridge.ik import DampedLeastSquaresIK, pose_error, site_pose
from sim_bridge.model import SimModelConfig, load_model

vectors = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-3)


@settings(max_examples=100, deadline=None)
@given(vectors, st.floats(0.0, np.pi - 1e-6))
@example([0.0, 0.0, -1.0], np.pi - 1e-6)  # just below π: the axis sign must survive
def test_rotation_log_inverts_exp(axis, angle) -> None:  # type: ignore[no-untyped-def]
    w = np.asarray(axis) / np.linalg.norm(axis) * angle
    rot = Rotation.from_rotvec(w).as_matrix()
    assert np.allclose(Rotation.from_rotvec(rotation_log(rot)).as_matrix(), rot, atol=1e-6)
    assert np.linalg.norm(rotation_log(rot)) == pytest.approx(angle, abs=1e-6)


def test_pose_error_is_zero_only_at_the_target() -> None:
    t = np.eye(4)
    t[:3, 3] = [0.1, 0.2, 0.3]
    assert np.allclose(pose_error(t, t), 0.0)
    moved = t.copy()
    moved[:3, 3] += [0.01, 0, 0]
    assert np.allclose(pose_error(moved, t), [0.01, 0, 0, 0, 0, 0])
    turned = t.copy()
    turned[:3, :3] = Rotation.from_rotvec([0, 0, 0.2]).as_matrix()
    assert np.allclose(pose_error(turned, t)[3:], [0, 0, 0.2])


def test_dls_reaches_a_reachable_bimanual_target() -> None:
    model = load_model(SimModelConfig(cameras=()))
    data = mujoco.MjData(model)
    for joint, value in rm.HOME_POSITIONS.items():
        data.qpos[model.joint(joint).qposadr[0]] = value
    joints = rm.LEFT_ARM_JOINTS + rm.RIGHT_ARM_JOINTS
    ik = DampedLeastSquaresIK(model, ["left_ee", "right_ee"], [model.joint(j).dofadr[0] for j in joints])
    mujoco.mj_kinematics(model, data)
    targets = {}
    for name, shift in (("left_ee", [0.05, 0.03, -0.06]), ("right_ee", [-0.03, -0.02, 0.08])):
        t = site_pose(data, model.site(name).id)
        t[:3, 3] += shift
        t[:3, :3] = t[:3, :3] @ Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix()
        targets[name] = t
    adr = [model.joint(j).qposadr[0] for j in joints]
    limits = np.array([model.jnt_range[model.joint(j).id] for j in joints])
    err = ik.solve_position(data, targets, adr, iterations=300, limits=limits)
    assert err < 1e-4
    for name, t in targets.items():
        assert np.allclose(site_pose(data, model.site(name).id), t, atol=1e-4)
    with pytest.raises(ValueError):
        DampedLeastSquaresIK(model, ["left_ee"], [0], damping=0.0)


@settings(max_examples=50, deadline=None)
@given(vectors, st.floats(0.0, 3.0))
def test_rotation_exp_matches_scipy(axis, angle) -> None:  # type: ignore[no-untyped-def]
    w = np.asarray(axis) / np.linalg.norm(axis) * angle
    assert np.allclose(rotation_exp(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-9)
