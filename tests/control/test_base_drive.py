"""Differential drive: geometry read off the model, and rolling without slip checked with
Pinocchio's kinematics of the real wheel joints."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from mof_core import robot_model as rm
from mof_core.control.base_drive import DifferentialDrive
from tests.control.helpers import pinocchio_model


@pytest.fixture(scope="module")
def drive() -> DifferentialDrive:
    return DifferentialDrive.from_model(pinocchio_model())


def test_geometry_from_the_model(drive: DifferentialDrive) -> None:
    assert drive.wheel_radius == rm.WHEEL_RADIUS and drive.wheel_separation == rm.WHEEL_SEPARATION
    assert drive.axle_centre == pytest.approx((0.228, 0.0))
    assert drive.wheel_signs == (-1.0, -1.0)  # both axes are -y: a positive rate drives backwards
    # the constants the model-free drive is built from are the model's
    nominal = DifferentialDrive.rby1()
    assert nominal.axle_centre == pytest.approx(drive.axle_centre, abs=1e-9)
    assert nominal.wheel_signs == drive.wheel_signs
    assert np.allclose(nominal.wheel_matrix, drive.wheel_matrix) and np.allclose(nominal.twist_matrix, drive.twist_matrix)


def test_inverse_round_trip(drive: DifferentialDrive) -> None:
    for v, w in [(0.2, 0.0), (0.0, 0.5), (-0.1, 0.3)]:
        assert drive.base_velocity(*drive.wheel_velocities(v, w)) == pytest.approx((v, w))
    wr, wl = drive.wheel_velocities(0.1, 0.0)
    assert wr == pytest.approx(-1.0) and wl == pytest.approx(-1.0)  # 0.1 m/s / 0.1 m, backwards sign
    wr, wl = drive.wheel_velocities(0.0, 1.0)  # turning left: the right wheel runs forward
    assert wr == pytest.approx(-0.265 / 0.1) and wl == pytest.approx(0.265 / 0.1)


@pytest.mark.parametrize(("v", "w"), [(0.3, 0.0), (0.0, 0.8), (0.2, -0.5), (-0.15, 0.4)])
def test_wheels_roll_without_slip(drive: DifferentialDrive, v: float, w: float) -> None:
    """The material point of each wheel touching the floor has zero velocity."""
    model = pinocchio_model()
    data = model.createData()
    q = pin.neutral(model)
    q[:3] = [1.0, -2.0, 0.0]
    q[3:7] = pin.Quaternion(pin.exp3(np.array([0.0, 0.0, 0.7]))).coeffs()
    qd = np.zeros(model.nv)
    qd[:6] = drive.twist_matrix @ np.array([v, w])
    rates = drive.wheel_velocities(v, w)
    for name, rate in zip(rm.WHEEL_JOINTS, rates):
        qd[model.joints[model.getJointId(name)].idx_v] = rate
    pin.forwardKinematics(model, data, q, qd)
    for name in rm.WHEEL_JOINTS:
        jid = model.getJointId(name)
        centre = data.oMi[jid].translation
        contact = centre - np.array([0.0, 0.0, drive.wheel_radius])
        vel = pin.getVelocity(model, data, jid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        v_contact = vel.linear + np.cross(vel.angular, contact - centre)
        np.testing.assert_allclose(v_contact, 0.0, atol=1e-12)
        assert centre[2] == pytest.approx(drive.wheel_radius)  # the axle height is the radius


def test_twist_moves_the_axle_centre_along_x(drive: DifferentialDrive) -> None:
    twist = drive.twist_matrix @ np.array([0.0, 1.0])  # pure rotation about the axle centre
    P = np.array([*drive.axle_centre, 0.0])
    v_P = twist[:3] + np.cross(twist[3:], P)
    np.testing.assert_allclose(v_P, 0.0, atol=1e-12)


def test_validation() -> None:
    with pytest.raises(ValueError, match="wheel_radius"):
        DifferentialDrive(0.0, 0.5, (0.0, 0.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="wheel_signs"):
        DifferentialDrive(0.1, 0.5, (0.0, 0.0), (0.5, 1.0))
