"""The wrench guard latches on either wrist above 120 N / 12 N·m and releases only on reset."""

from __future__ import annotations

import numpy as np
import pytest

from mof_core.control.config import GuardConfig
from mof_core.control.guard import WrenchGuard


@pytest.mark.parametrize("side", ["left", "right"])
def test_force_threshold(side: str) -> None:
    g = WrenchGuard(GuardConfig())
    below = np.array([70.0, 0.0, 97.0])  # |F| = 119.6
    assert not g.check(side, below, np.zeros(3))
    above = np.array([70.0, 0.0, 98.0])  # |F| = 120.4
    assert g.check(side, above, np.zeros(3))
    assert g.latched and g.side == side
    np.testing.assert_allclose(g.wrench, [70.0, 0.0, 98.0, 0.0, 0.0, 0.0])
    assert side in g.reason() and "120" in g.reason()


def test_torque_threshold() -> None:
    g = WrenchGuard(GuardConfig())
    assert not g.check("left", np.zeros(3), np.array([0.0, 11.99, 0.0]))
    assert g.check("left", np.zeros(3), np.array([0.0, 7.0, -9.8]))  # |τ| = 12.04


def test_latch_holds_until_reset_and_keeps_the_tripping_wrench() -> None:
    g = WrenchGuard(GuardConfig())
    g.check("right", np.array([0.0, 150.0, 0.0]), np.zeros(3))
    for _ in range(10):
        assert g.check("left", np.zeros(3), np.zeros(3))  # calm readings do not release it
    np.testing.assert_allclose(g.wrench[:3], [0.0, 150.0, 0.0])
    assert g.side == "right"
    g.reset()
    assert not g.latched and g.side == "" and not g.wrench.any() and g.reason() == ""
    assert not g.check("left", np.zeros(3), np.zeros(3))


def test_custom_limits() -> None:
    g = WrenchGuard(GuardConfig(force_limit_n=10.0, torque_limit_nm=1.0))
    assert g.check("left", np.array([0.0, 0.0, 10.5]), np.zeros(3))
