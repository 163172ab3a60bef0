"""Whole-body differential IK QP on the RB-Y1 model: the objective is pink's, limits hold over many
random targets, the torso–base bound holds, targets are reached, and a failed solve says why."""

from __future__ import annotations

import numpy as np
import pink
import pinocchio as pin
import pytest
from pink.limits import ConfigurationLimit, VelocityLimit
from pink.tasks import DampingTask, FrameTask, PostureTask

from mof_core import robot_model as rm
from mof_core.control import native_cycle
from mof_core.control.config import IKConfig
from mof_core.control.ik_qp import N_BASE, QP_JOINTS, WholeBodyIK
from tests.control.helpers import full_configuration, home_positions, pinocchio_model

DT = 0.01


def random_configuration(model: pin.Model, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
    lo, hi = model.lowerPositionLimit.copy(), model.upperPositionLimit.copy()
    lo[~np.isfinite(lo)], hi[~np.isfinite(hi)] = -1.0, 1.0
    q = pin.randomConfiguration(model, lo + margin * (hi - lo), hi - margin * (hi - lo))
    q[:3] = rng.normal(size=3)
    q[3:7] = pin.Quaternion(pin.exp3(rng.normal(size=3))).coeffs()
    return q


def random_targets(ik: WholeBodyIK, rng: np.random.Generator, scale: float) -> tuple[np.ndarray, np.ndarray]:
    tp = np.array([ik.ee_pose(k).translation for k in range(2)]) + rng.normal(scale=scale, size=(2, 3))
    tr = np.array([ik.ee_pose(k).rotation @ pin.exp3(rng.normal(scale=4 * scale, size=3)) for k in range(2)])
    return tp, tr


def pink_problem(model: pin.Model, cfg: IKConfig, q: np.ndarray, tp: np.ndarray, tr: np.ndarray):  # type: ignore[no-untyped-def]
    """The same IK written with pin-pink's tasks."""
    conf = pink.Configuration(model, model.createData(), q)
    tasks = []
    for k, name in enumerate(("left_ee", "right_ee")):
        task = FrameTask(name, position_cost=cfg.position_weight, orientation_cost=cfg.orientation_weight, gain=cfg.ee_gain)
        task.set_target(pin.SE3(tr[k], tp[k]))
        tasks.append(task)
    cost = np.zeros(model.nv - 6)
    q_nominal = q.copy()
    nominal = dict(zip(QP_JOINTS, (*cfg.torso_nominal, *cfg.arm_nominal)))
    for name in QP_JOINTS:
        joint = model.joints[model.getJointId(name)]
        cost[joint.idx_v - 6] = cfg.torso_posture_weight if name.startswith("torso") else cfg.arm_posture_weight
        q_nominal[joint.idx_q] = nominal[name]
    posture = PostureTask(cost=cost, gain=cfg.posture_gain)
    posture.set_target(q_nominal)
    # The paper's base weights penalize the base's displacement per cycle in a velocity-space
    # objective: pink's FrameTask on the displacement carries them times dt (ik_qp, "Units").
    base = FrameTask("base", position_cost=cfg.base_translation_weight * DT, orientation_cost=cfg.base_rotation_weight * DT)
    base.set_target(conf.get_transform_frame_to_world("base"))
    tasks += [posture, DampingTask(cost=cfg.joint_regularization_weight), base]
    return pink.build_ik(conf, tasks, DT, damping=cfg.damping, limits=[])


@pytest.mark.parametrize("assembly", ["c", "numpy"])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("cfg", [IKConfig(), IKConfig(arm_posture_weight=3.0, ee_gain=0.6, posture_gain=0.4)])
def test_objective_equals_pinks_on_the_drive_subspace(seed: int, cfg: IKConfig, assembly: str) -> None:
    """Both assemblies (`native_cycle`'s C and the numpy one) against pink's own."""
    if assembly == "c" and native_cycle.library() is None:
        pytest.skip(f"no C assembly: {native_cycle.unavailable_reason()}")
    model = pinocchio_model()
    ik = WholeBodyIK(model, cfg, DT, assembly)
    rng = np.random.default_rng(seed)
    q = random_configuration(model, rng)
    ik.forward(q)
    tp, tr = random_targets(ik, rng, 0.05)
    result = ik.solve(q, tp, tr)
    assert result.ok, result.reason
    problem = pink_problem(model, cfg, q, tp, tr)
    H_pink, c_pink = ik.S.T @ problem.P @ ik.S, ik.S.T @ problem.q
    np.testing.assert_allclose(ik.H, H_pink, rtol=1e-10, atol=1e-10 * np.abs(H_pink).max())
    np.testing.assert_allclose(ik.f, c_pink, rtol=1e-10, atol=1e-10 * np.abs(c_pink).max())


def test_joint_bounds_equal_pinks_limits() -> None:
    model = pinocchio_model().copy()
    for name in QP_JOINTS:
        joint = model.joints[model.getJointId(name)]
        model.velocityLimit[joint.idx_v] = rm.JOINT_VELOCITY_LIMITS[name]
    ik = WholeBodyIK(model, IKConfig(), DT)
    q = random_configuration(model, np.random.default_rng(5))
    ik.forward(q)
    ik.solve(q, *random_targets(ik, np.random.default_rng(6), 0.05))
    conf = pink.Configuration(model, model.createData(), q)
    G1, h1 = ConfigurationLimit(model, config_limit_gain=0.5).compute_qp_inequalities(conf, DT)
    G2, h2 = VelocityLimit(model).compute_qp_inequalities(conf, DT)
    for name, k in zip(QP_JOINTS, range(N_BASE, N_BASE + len(QP_JOINTS))):
        col = model.joints[model.getJointId(name)].idx_v
        upper = min(h[r] for G, h in ((G1, h1), (G2, h2)) for r in np.flatnonzero(G[:, col] > 0.5))
        lower = max(-h[r] for G, h in ((G1, h1), (G2, h2)) for r in np.flatnonzero(G[:, col] < -0.5))
        assert ik.upper[k] == pytest.approx(upper, abs=1e-12), name
        assert ik.lower[k] == pytest.approx(lower, abs=1e-12), name


def test_limits_hold_over_many_random_targets() -> None:
    model = pinocchio_model()
    ik = WholeBodyIK(model, IKConfig(), DT)
    rng = np.random.default_rng(7)
    v_max = np.array([rm.JOINT_VELOCITY_LIMITS[n] for n in QP_JOINTS])
    wheel_max = np.array([rm.JOINT_VELOCITY_LIMITS[n] for n in rm.WHEEL_JOINTS])
    active = 0
    for trial in range(300):
        q = random_configuration(model, rng, margin=0.0 if trial % 3 else 0.01)
        ik.forward(q)
        tp, tr = random_targets(ik, rng, scale=0.3)
        result = ik.solve(q, tp, tr)
        assert result.ok, result.reason
        u = result.velocity
        joints = u[N_BASE:]
        assert np.all(np.abs(joints) <= v_max * (1 + 1e-9))
        q_next = q[ik.idx_q] + DT * joints
        assert np.all(q_next >= ik.q_min - 1e-9) and np.all(q_next <= ik.q_max + 1e-9)
        wheels = ik.drive.wheel_matrix @ u[:N_BASE]
        assert np.all(np.abs(wheels) <= wheel_max * (1 + 1e-9))
        active += int(np.any(np.isclose(np.abs(joints), v_max, rtol=1e-6)))
    assert active > 100  # the targets were far enough to saturate: the limits were tested


def test_limits_and_torso_bound_hold_while_chasing_unreachable_targets() -> None:
    """Integrate the solution for 600 cycles toward targets that keep jumping far away: joint
    limits and the (nonlinear) torso–base displacement stay inside their bounds."""
    model = pinocchio_model()
    cfg = IKConfig(torso_posture_weight=0.0)  # nothing pulls the torso back but the bound
    ik = WholeBodyIK(model, cfg, DT)
    rng = np.random.default_rng(11)
    q = full_configuration(model, home_positions(), np.eye(4))
    worst = 0.0
    for cycle in range(600):
        ik.forward(q)
        if cycle % 50 == 0:
            tp = np.array([ik.ee_pose(k).translation for k in range(2)]) + rng.uniform(-0.8, 0.8, size=(2, 3))
            tp[:, 0] += 0.6  # mostly ahead and far: the torso leans toward them
            tr = np.array([pin.exp3(rng.normal(size=3)) for _ in range(2)])
        worst = max(worst, float(np.abs(ik.torso_base_offset() - ik.torso_reference).max()))
        result = ik.solve(q, tp, tr)
        assert result.ok, result.reason
        v = np.zeros(model.nv)
        v[:6] = ik.B @ result.velocity[:N_BASE]
        v[ik.idx_v] = result.velocity[N_BASE:]
        q = pin.integrate(model, q, v * DT)
        qj = q[ik.idx_q]
        assert np.all(qj >= ik.q_min - 1e-9) and np.all(qj <= ik.q_max + 1e-9)
    assert worst <= 0.15 + 1e-3  # linearization error over one 10 ms step only
    assert worst > 0.1  # the bound was approached
    assert ik.torso_reference[0] > 0.1  # the home torso leans ahead: the bound is relative to it


def test_reaches_a_reachable_target() -> None:
    model = pinocchio_model()
    ik = WholeBodyIK(model, IKConfig(), DT)
    q = full_configuration(model, home_positions(), np.eye(4))
    ik.forward(q)
    tp = np.array([ik.ee_pose(k).translation for k in range(2)]) + np.array([[0.05, 0.03, -0.04], [0.02, -0.05, 0.06]])
    tr = np.array([ik.ee_pose(k).rotation @ pin.exp3(np.array([0.1, -0.1, 0.2])) for k in range(2)])
    for _ in range(200):
        ik.forward(q)
        result = ik.solve(q, tp, tr)
        v = np.zeros(model.nv)
        v[:6] = ik.B @ result.velocity[:N_BASE]
        v[ik.idx_v] = result.velocity[N_BASE:]
        q = pin.integrate(model, q, v * DT)
    ik.forward(q)
    for k in range(2):
        assert np.linalg.norm(ik.ee_pose(k).translation - tp[k]) < 1e-5
        assert np.linalg.norm(pin.log3(ik.ee_pose(k).rotation.T @ tr[k])) < 1e-4


def test_a_failed_solve_gives_zero_velocity_and_the_reason() -> None:
    model = pinocchio_model()
    ik = WholeBodyIK(model, IKConfig(qp_iteration_limit=1), DT)
    q = full_configuration(model, home_positions(), np.eye(4))
    ik.forward(q)
    tp = np.array([ik.ee_pose(k).translation for k in range(2)]) + np.array([[0.3, 0.2, 0.1], [0.3, -0.2, -0.1]])
    result = ik.solve(q, tp, np.array([ik.ee_pose(k).rotation for k in range(2)]))
    assert not result.ok and "iteration limit" in result.reason
    assert not result.velocity.any()


def test_refuses_a_model_without_root_joint() -> None:
    model = pinocchio_model().copy()
    model.names[1] = "world_j"
    with pytest.raises(ValueError, match="root_joint"):
        WholeBodyIK(model, IKConfig(), DT)


def test_a_disabled_base_stays_put() -> None:
    model = pinocchio_model()
    ik = WholeBodyIK(model, IKConfig(base_enabled=False), DT)
    rng = np.random.default_rng(3)
    for _ in range(30):
        q = random_configuration(model, rng)
        ik.forward(q)
        result = ik.solve(q, *random_targets(ik, rng, scale=0.4))
        assert result.ok, result.reason
        assert not result.velocity[:N_BASE].any()
        assert np.abs(result.velocity[N_BASE:]).max() > 0.0


def test_the_acceleration_window_is_clipped_into_the_box_exactly() -> None:
    """The window's bounds are np.clip(x₀ ∓ a_max dt², box) to the bit (written as maximum then
    minimum, np.clip's arithmetic without its wrapper), also where the box excludes the window."""
    model = pinocchio_model()
    ik = WholeBodyIK(model, IKConfig(), DT)
    rng = np.random.default_rng(5)
    n = N_BASE + len(QP_JOINTS)
    checked = clipped = 0
    home = full_configuration(model, home_positions(), np.eye(4))
    for scale in (0.01, 0.1, 1.0, 3.0):
        for _ in range(10):
            q = home.copy()
            q[7:] += rng.normal(scale=0.05, size=q.size - 7)
            ik.forward(q)
            previous = rng.normal(scale=scale, size=n)
            result = ik.solve(q, *random_targets(ik, rng, scale=0.02), previous_velocity=previous)
            if not result.ok or np.array_equal(ik.lower[:n], ik.box_lower):
                continue  # failed, or solved again with the box alone
            x0 = previous * DT
            assert np.array_equal(ik.lower[:n], np.clip(x0 - ik._acc_dt2, ik.box_lower, ik.box_upper))
            assert np.array_equal(ik.upper[:n], np.clip(x0 + ik._acc_dt2, ik.box_lower, ik.box_upper))
            checked += 1
            clipped += bool((ik.lower[:n] != x0 - ik._acc_dt2).any())
    assert checked >= 20 and clipped >= 3
