"""The 1 Hz first-order low-pass: exact discretization, step response, SO(3) geodesic decay."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from mof_core.control.lowpass import PoseLowPass, VectorLowPass, smoothing_factor


def test_smoothing_factor_formula_and_validation() -> None:
    assert smoothing_factor(1.0, 0.01) == pytest.approx(1 - math.exp(-2 * math.pi * 0.01))
    with pytest.raises(ValueError, match="cutoff_hz"):
        smoothing_factor(0.0, 0.01)
    with pytest.raises(ValueError, match="dt"):
        smoothing_factor(1.0, float("nan"))


def test_step_response_reaches_63_percent_after_one_time_constant() -> None:
    dt, fc = 0.01, 1.0
    tau = 1.0 / (2 * math.pi * fc)
    f = PoseLowPass(fc, dt)
    f.reset(np.zeros(3), np.eye(3))
    target = np.array([1.0, -2.0, 0.5])
    samples = []
    for _ in range(300):
        f.update(target, np.eye(3))
        samples.append(f.position.copy())
    y = np.array(samples)
    # continuous response 1 - exp(-t/τ), exact at the samples for a held input
    times = dt * np.arange(1, 301)
    np.testing.assert_allclose(y, np.outer(1 - np.exp(-times / tau), target), atol=1e-9)
    k = round(tau / dt)
    assert y[k - 1, 0] == pytest.approx(1 - math.exp(-k * dt / tau), abs=1e-9)
    assert 0.6 < y[k - 1, 0] < 0.67


def test_constant_input_is_a_fixed_point_and_first_update_starts_there() -> None:
    f = PoseLowPass(1.0, 0.01)
    R = pin.exp3(np.array([0.3, -0.2, 1.0]))
    p = np.array([0.5, 0.1, 1.2])
    f.update(p, R)  # not reset: starts at the input
    for _ in range(50):
        f.update(p, R)
    np.testing.assert_allclose(f.position, p, atol=1e-12)
    np.testing.assert_allclose(f.rotation, R, atol=1e-12)


def test_rotation_decays_along_the_geodesic_by_one_minus_beta() -> None:
    f = PoseLowPass(1.0, 0.01)
    f.reset(np.zeros(3), np.eye(3))
    target = pin.exp3(np.array([0.0, 2.0, 1.0]))
    angle = np.linalg.norm(pin.log3(target))
    for n in range(1, 101):
        f.update(np.zeros(3), target)
        R = f.rotation
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.norm(pin.log3(R.T @ target)) == pytest.approx(angle * (1 - f.beta) ** n, rel=1e-6)
        # stays on the geodesic from I to the target: same axis
        axis = pin.log3(R)
        assert np.linalg.norm(np.cross(axis, pin.log3(target))) < 1e-9


def test_vector_lowpass_matches_pose_position() -> None:
    a, b = VectorLowPass(1.0, 0.01, 3), PoseLowPass(1.0, 0.01)
    a.reset(np.zeros(3))
    b.reset(np.zeros(3), np.eye(3))
    for x in np.linspace(0, 1, 20):
        u = np.array([x, 2 * x, -x])
        a.update(u)
        b.update(u, np.eye(3))
    np.testing.assert_allclose(a.value, b.position, atol=1e-12)
