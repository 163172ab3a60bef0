"""Admittance: a constant wrench settles to the offset the stiffness predicts, with the damping's
time constant, in the tool frame's axes; the offsets are clipped."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from mof_core.control.admittance import Admittance
from mof_core.control.config import AdmittanceConfig

DT = 0.01


I3 = np.eye(3)


def settle(adm: Admittance, force, torque, R_ee=I3, R_ref=I3, steps=400) -> None:  # type: ignore[no-untyped-def]
    for _ in range(steps):
        adm.update(np.asarray(force, float), np.asarray(torque, float), R_ee, R_ref)


def test_constant_force_gives_f_over_k() -> None:
    adm = Admittance(AdmittanceConfig(), DT)
    settle(adm, [6.0, -3.0, 9.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(adm.translation, np.array([6.0, -3.0, 9.0]) / 300.0, atol=1e-9)
    np.testing.assert_allclose(adm.rotation, 0.0, atol=1e-12)


def test_constant_torque_gives_tau_over_k_rot() -> None:
    adm = Admittance(AdmittanceConfig(), DT)
    settle(adm, [0.0, 0.0, 0.0], [0.1, -0.2, 0.05], steps=2000)  # time constant 0.2 s
    np.testing.assert_allclose(adm.rotation, [0.1, -0.2, 0.05], atol=1e-9)


def test_anisotropic_stiffness_and_time_constant() -> None:
    cfg = AdmittanceConfig(stiffness_translational=(100.0, 200.0, 400.0), damping_translational=(10.0, 10.0, 10.0))
    adm = Admittance(cfg, DT)
    force = np.array([4.0, 4.0, 4.0])
    settle(adm, force, np.zeros(3), steps=1)
    # one exact ZOH step from rest: x = x_ss (1 - exp(-K dt / D))
    k = np.array([100.0, 200.0, 400.0])
    np.testing.assert_allclose(adm.translation, force / k * (1 - np.exp(-k * DT / 10.0)), atol=1e-12)
    settle(adm, force, np.zeros(3), steps=500)
    np.testing.assert_allclose(adm.translation, force / k, atol=1e-9)


def test_offsets_are_in_the_reference_frame_axes() -> None:
    """The wrench is measured in the tool frame of R_ee; the offset is applied in R_ref's axes:
    the commanded position moves by R_ee F / K in the world whatever R_ref is."""
    adm = Admittance(AdmittanceConfig(), DT)
    R_ee = pin.exp3(np.array([0.3, 0.5, -0.2]))
    R_ref = pin.exp3(np.array([0.35, 0.45, -0.1]))
    f_tool = np.array([3.0, 0.0, -6.0])
    settle(adm, f_tool, np.zeros(3), R_ee, R_ref)
    p_ref = np.array([0.5, 0.2, 1.0])
    p, R = np.zeros(3), np.zeros((3, 3))
    adm.apply(p_ref, R_ref, p, R)
    np.testing.assert_allclose(p - p_ref, R_ee @ f_tool / 300.0, atol=1e-9)
    np.testing.assert_allclose(R, R_ref, atol=1e-12)


def test_torque_rotates_the_command_about_the_torque_axis() -> None:
    adm = Admittance(AdmittanceConfig(), DT)
    tau = np.array([0.0, 0.0, 0.3])
    settle(adm, np.zeros(3), tau, steps=2000)
    p, R = np.zeros(3), np.zeros((3, 3))
    adm.apply(np.zeros(3), np.eye(3), p, R)
    np.testing.assert_allclose(pin.log3(R), tau / 1.0, atol=1e-8)


def test_desired_wrench_and_force_gain() -> None:
    cfg = AdmittanceConfig(desired_wrench=(0.0, 0.0, 3.0, 0.0, 0.0, 0.0))
    adm = Admittance(cfg, DT)
    settle(adm, [0.0, 0.0, 3.0], np.zeros(3))
    np.testing.assert_allclose(adm.translation, 0.0, atol=1e-12)  # the desired force gives no offset
    cfg = AdmittanceConfig(force_gain=(0.01, 0.0, 0.0))
    adm = Admittance(cfg, DT)
    settle(adm, [3.0, 3.0, 0.0], np.zeros(3))
    np.testing.assert_allclose(adm.translation, [3.0 * (1 + 7.0 * 0.01) / 300.0, 3.0 / 300.0, 0.0], atol=1e-9)


def test_offsets_are_clipped_and_disabled_does_nothing() -> None:
    adm = Admittance(AdmittanceConfig(), DT)
    settle(adm, [300.0, 0.0, 0.0], [0.0, 5.0, 0.0], steps=3000)
    assert np.linalg.norm(adm.translation) == pytest.approx(0.1)
    assert np.linalg.norm(adm.rotation) == pytest.approx(0.5)
    off = Admittance(AdmittanceConfig(enabled=False), DT)
    settle(off, [50.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    assert not off.translation.any() and not off.rotation.any()
    adm.reset()
    assert not adm.translation.any() and not adm.rotation.any()


def test_bad_dt() -> None:
    with pytest.raises(ValueError, match="dt"):
        Admittance(AdmittanceConfig(), -0.01)
    assert np.all(np.isfinite(Admittance(AdmittanceConfig(), 1.0)._decay))
