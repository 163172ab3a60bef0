"""Interpolation between 5 Hz targets: lines for positions, geodesics on SO(3) for rotations."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mof_core.control.interpolation import lerp, segment_rotvecs, slerp, slerp_matrices

vec3 = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)
fraction = st.floats(0.0, 1.0)


@settings(max_examples=60, deadline=None)
@given(vec3, vec3, fraction)
def test_lerp_is_the_straight_line(a: np.ndarray, b: np.ndarray, s: float) -> None:
    p = lerp(a, b, s)
    np.testing.assert_allclose(p, (1 - s) * a + s * b, atol=1e-12)
    out = np.zeros(3)
    lerp(a, b, s, out=out)
    np.testing.assert_allclose(out, p, atol=1e-12)
    # distances along the line add up
    assert np.linalg.norm(p - a) + np.linalg.norm(b - p) == pytest.approx(np.linalg.norm(b - a), abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(vec3, vec3, fraction)
def test_slerp_follows_the_geodesic(wa: np.ndarray, wb: np.ndarray, s: float) -> None:
    Ra, Rb = pin.exp3(wa), pin.exp3(wb)
    R = slerp_matrices(Ra, Rb, s)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
    total = np.linalg.norm(pin.log3(Ra.T @ Rb))
    # the angle from Ra grows linearly in s and the two parts add up to the whole angle
    assert np.linalg.norm(pin.log3(Ra.T @ R)) == pytest.approx(s * total, abs=1e-6)
    assert np.linalg.norm(pin.log3(R.T @ Rb)) == pytest.approx((1 - s) * total, abs=1e-6)


def test_slerp_endpoints_and_precomputed_segments() -> None:
    rng = np.random.default_rng(1)
    rots = np.stack([pin.exp3(rng.normal(size=3)) for _ in range(5)])
    omegas = segment_rotvecs(rots)
    assert omegas.shape == (4, 3)
    for i in range(4):
        np.testing.assert_allclose(slerp(rots[i], omegas[i], 0.0), rots[i], atol=1e-12)
        np.testing.assert_allclose(slerp(rots[i], omegas[i], 1.0), rots[i + 1], atol=1e-9)
        out = np.zeros((3, 3))
        slerp(rots[i], omegas[i], 0.3, out=out)
        np.testing.assert_allclose(out, slerp_matrices(rots[i], rots[i + 1], 0.3), atol=1e-9)


def test_segment_rotvecs_refuses_bad_shapes() -> None:
    with pytest.raises(ValueError, match=r"\(N, 3, 3\)"):
        segment_rotvecs(np.zeros((4, 3)))
