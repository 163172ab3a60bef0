"""Property tests of mof_core.rotation: agreement with SciPy, round trips, the column-6D property
(rotating a pose rotates its columns linearly) and why row-6D lacks it, projections, autograd."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from mof_core import rotation as rot

torch.set_num_threads(1)
SETTINGS = settings(max_examples=40, deadline=None)

seeds = st.integers(0, 2**31 - 1)


def random_rotations(n: int, seed: int) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_matrix()


def is_rotation(R: np.ndarray, tol: float = 1e-9) -> bool:
    eye = np.eye(3)
    return bool(np.abs(np.swapaxes(R, -1, -2) @ R - eye).max() < tol and (np.linalg.det(R) > 0).all())


# ------------------------------------------------------------------ clean conversions vs SciPy
@SETTINGS
@given(seeds)
def test_col6_round_trip_and_layout(seed: int) -> None:
    R = random_rotations(8, seed)
    d6 = rot.matrix_to_col6(R)
    np.testing.assert_allclose(d6[:, :3], R[:, :, 0])
    np.testing.assert_allclose(d6[:, 3:], R[:, :, 1])
    np.testing.assert_allclose(rot.col6_to_matrix(d6), R, atol=1e-12)


@SETTINGS
@given(seeds, st.booleans())
def test_quaternion_agrees_with_scipy(seed: int, scalar_first: bool) -> None:
    r = Rotation.random(8, random_state=seed)
    q_xyzw = r.as_quat()
    q = q_xyzw if not scalar_first else np.concatenate([q_xyzw[:, 3:], q_xyzw[:, :3]], axis=1)
    np.testing.assert_allclose(rot.quaternion_to_matrix(q, scalar_first=scalar_first), r.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(rot.quaternion_to_matrix(-3.0 * q, scalar_first=scalar_first), r.as_matrix(), atol=1e-12)
    back = rot.matrix_to_quaternion(r.as_matrix(), scalar_first=scalar_first)
    sign = np.sign((back * q).sum(-1, keepdims=True))  # q and −q are one rotation
    np.testing.assert_allclose(back * sign, q, atol=1e-12)
    w = back[:, 0] if scalar_first else back[:, 3]
    assert (w >= 0).all()


def test_matrix_to_quaternion_stable_near_pi() -> None:
    """Shepperd's branch selection: 180° rotations (w = 0) come back exactly."""
    r = Rotation.from_rotvec(np.pi * np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]], float) /
                             np.linalg.norm([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]], axis=1)[:, None])
    q = rot.matrix_to_quaternion(r.as_matrix())
    np.testing.assert_allclose(rot.quaternion_to_matrix(q), r.as_matrix(), atol=1e-9)


@SETTINGS
@given(arrays(np.float64, (6, 3), elements=st.floats(-3.0, 3.0)))
def test_axis_angle_agrees_with_scipy(v: np.ndarray) -> None:
    R = rot.axis_angle_to_matrix(v)
    np.testing.assert_allclose(R, Rotation.from_rotvec(v).as_matrix(), atol=1e-10)
    back = rot.matrix_to_axis_angle(R)
    np.testing.assert_allclose(rot.axis_angle_to_matrix(back), R, atol=1e-9)
    assert (np.linalg.norm(back, axis=-1) <= np.pi + 1e-9).all()


def test_axis_angle_keeps_the_axis_just_below_pi() -> None:
    """Just below π the quaternion's w is ~0: the log keeps the axis' sign and the angle."""
    for axis in ([0.0, 0.0, -1.0], [1.0, -2.0, 3.0]):
        v = (np.pi - 1e-6) * np.asarray(axis) / np.linalg.norm(axis)
        np.testing.assert_allclose(rot.matrix_to_axis_angle(Rotation.from_rotvec(v).as_matrix()), v, atol=1e-6)


def test_axis_angle_small_angles_are_smooth() -> None:
    v = np.array([[0.0, 0.0, 0.0], [1e-9, -2e-9, 3e-9], [1e-5, 0.0, 0.0]])
    np.testing.assert_allclose(rot.axis_angle_to_matrix(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(rot.matrix_to_axis_angle(Rotation.from_rotvec(v).as_matrix()), v, atol=1e-12)


@SETTINGS
@given(seeds)
def test_row6_is_pytorch3d_convention_and_converts_to_col6(seed: int) -> None:
    R = random_rotations(8, seed)
    row6 = rot.matrix_to_row6(R)
    np.testing.assert_allclose(row6, R[:, :2, :].reshape(8, 6))  # pytorch3d matrix_to_rotation_6d
    np.testing.assert_allclose(rot.row6_to_matrix(row6), R, atol=1e-12)
    np.testing.assert_allclose(rot.row6_to_col6(row6), rot.matrix_to_col6(R), atol=1e-12)
    np.testing.assert_allclose(rot.col6_to_row6(rot.matrix_to_col6(R)), row6, atol=1e-12)


def test_to_col6_brings_in_every_dataset_representation() -> None:
    r = Rotation.random(12, random_state=11)
    want = rot.matrix_to_col6(r.as_matrix())
    q = r.as_quat()
    given_as = {
        "col6": want,
        "row6": rot.matrix_to_row6(r.as_matrix()),
        "matrix": r.as_matrix(),
        "quaternion_xyzw": q,
        "quaternion_wxyz": np.concatenate([q[:, 3:], q[:, :3]], axis=1),
        "axis_angle": r.as_rotvec(),
    }
    assert set(given_as) == set(rot.REPRESENTATIONS)
    for name, value in given_as.items():
        np.testing.assert_allclose(rot.to_col6(value, name), want, atol=1e-12, err_msg=name)
    with pytest.raises(ValueError, match="unknown rotation representation 'euler'"):
        rot.to_col6(q, "euler")
    with pytest.raises(ValueError, match=r"rot must have shape \(\.\.\., 4\)"):
        rot.to_col6(want, "quaternion_wxyz")


# ------------------------------------------------------------------ the column-6D property
@SETTINGS
@given(seeds)
def test_col6_of_rotated_pose_is_rotated_columns(seed: int) -> None:
    R = random_rotations(16, seed)
    Q = random_rotations(1, seed + 1)[0]
    d6 = rot.matrix_to_col6(Q @ R)
    np.testing.assert_allclose(d6[:, :3], R[:, :, 0] @ Q.T, atol=1e-12)
    np.testing.assert_allclose(d6[:, 3:], R[:, :, 1] @ Q.T, atol=1e-12)


def _best_linear_fit_residual(inputs: np.ndarray, outputs: np.ndarray) -> float:
    A, *_ = np.linalg.lstsq(inputs, outputs, rcond=None)
    return float(np.abs(inputs @ A - outputs).max())


def test_row6_does_not_transform_linearly_but_col6_does() -> None:
    """For a fixed frame change Q, col6(QR) is a linear function of col6(R) (blockdiag(Q, Q));
    row6(QR) is no linear function of row6(R): the best least-squares 6×6 map leaves a large
    residual, because the new rows need the unstored third row."""
    R = random_rotations(200, 0)
    Q = random_rotations(1, 1)[0]
    col_in, col_out = rot.matrix_to_col6(R), rot.matrix_to_col6(Q @ R)
    row_in, row_out = rot.matrix_to_row6(R), rot.matrix_to_row6(Q @ R)
    assert _best_linear_fit_residual(col_in, col_out) < 1e-10
    assert _best_linear_fit_residual(row_in, row_out) > 0.1


# ------------------------------------------------------------------ projections
@SETTINGS
@given(arrays(np.float64, (5, 6), elements=st.floats(-2.0, 2.0)))
def test_gram_schmidt_and_svd_give_rotations(d6: np.ndarray) -> None:
    d6 = d6 + np.array([1.0, 0, 0, 0, 1.0, 0])  # keep away from the degenerate set
    a1, a2 = d6[:, :3], d6[:, 3:]
    good = (np.linalg.norm(a1, axis=1) > 1e-3) & (np.linalg.norm(np.cross(a1, a2), axis=1) > 1e-3)
    d6 = d6[good]
    if not len(d6):
        return
    R = rot.col6_to_matrix(d6)
    assert is_rotation(R)
    np.testing.assert_allclose(R[:, :, 0], d6[:, :3] / np.linalg.norm(d6[:, :3], axis=1, keepdims=True), atol=1e-12)
    p = rot.project_col6(d6, "svd")
    cols = np.stack([p[:, :3], p[:, 3:]], axis=-1)
    np.testing.assert_allclose(np.swapaxes(cols, -1, -2) @ cols, np.broadcast_to(np.eye(2), (len(d6), 2, 2)), atol=1e-9)
    # orthogonal projection: never farther from the input than the Gram-Schmidt pair
    gs = rot.project_col6(d6, "gram_schmidt")
    assert (np.linalg.norm(p - d6, axis=1) <= np.linalg.norm(gs - d6, axis=1) + 1e-9).all()


def test_projections_fix_rotations() -> None:
    R = random_rotations(20, 3)
    d6 = rot.matrix_to_col6(R)
    np.testing.assert_allclose(rot.project_col6(d6, "svd"), d6, atol=1e-12)
    np.testing.assert_allclose(rot.project_col6(d6, "gram_schmidt"), d6, atol=1e-12)
    np.testing.assert_allclose(rot.project_to_so3(R), R, atol=1e-12)


def test_project_to_so3_is_nearest_rotation() -> None:
    rng = np.random.default_rng(0)
    M = rng.normal(size=(30, 3, 3))
    P = rot.project_to_so3(M)
    assert is_rotation(P)
    others = random_rotations(200, 5)
    d_best = np.linalg.norm((M - P).reshape(30, 9), axis=1)
    d_other = np.linalg.norm((M[:, None] - others[None]).reshape(30, 200, 9), axis=2).min(axis=1)
    assert (d_best <= d_other + 1e-12).all()


# ------------------------------------------------------------------ torch, dtypes, autograd
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_matches_numpy_and_keeps_dtype(dtype: torch.dtype) -> None:
    R = random_rotations(10, 7)
    Rt = torch.tensor(R, dtype=dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for f in (rot.matrix_to_col6, rot.matrix_to_row6, rot.matrix_to_quaternion, rot.matrix_to_axis_angle, rot.project_to_so3):
        out = f(Rt)
        assert isinstance(out, torch.Tensor) and out.dtype == dtype
        np.testing.assert_allclose(out.numpy(), f(R), atol=tol)
    d6 = torch.tensor(rot.matrix_to_col6(R), dtype=dtype)
    np.testing.assert_allclose(rot.col6_to_matrix(d6).numpy(), R, atol=tol)
    np.testing.assert_allclose(rot.project_col6(d6 * 1.3).numpy(), d6.numpy(), atol=tol)
    Rnp = rot.col6_to_matrix(rot.matrix_to_col6(R.astype(np.float32)))
    assert Rnp.dtype == np.float32


def test_autograd_through_decoders() -> None:
    rng = np.random.default_rng(1)
    d6 = torch.tensor(rot.matrix_to_col6(random_rotations(3, 2)) + 0.1 * rng.normal(size=(3, 6)), requires_grad=True)
    assert torch.autograd.gradcheck(rot.col6_to_matrix, (d6,))
    assert torch.autograd.gradcheck(lambda x: rot.project_col6(x, "svd"), (d6,))
    v = torch.tensor(rng.normal(size=(4, 3)), requires_grad=True)
    assert torch.autograd.gradcheck(rot.axis_angle_to_matrix, (v,))
    R = torch.tensor(random_rotations(4, 9), requires_grad=True)
    assert torch.autograd.gradcheck(rot.matrix_to_quaternion, (R,))
    q = torch.tensor(rng.normal(size=(4, 4)), requires_grad=True)
    assert torch.autograd.gradcheck(rot.quaternion_to_matrix, (q,))


# ------------------------------------------------------------------ bad input
def test_bad_input_raises_naming_the_argument() -> None:
    with pytest.raises(ValueError, match=r"R must have shape \(\.\.\., 3, 3\)"):
        rot.matrix_to_col6(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="d6 must have shape"):
        rot.col6_to_matrix(np.zeros((4, 5)))
    bad = rot.matrix_to_col6(random_rotations(2, 0))
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="d6 contains NaN"):
        rot.col6_to_matrix(bad)
    with pytest.raises(ValueError, match="q has"):
        rot.quaternion_to_matrix(np.zeros(4))
    with pytest.raises(ValueError, match="parallel"):
        rot.col6_to_matrix(np.array([1.0, 0, 0, 2.0, 0, 0]))
    with pytest.raises(ValueError, match="zero norm"):
        rot.col6_to_matrix(np.array([0.0, 0, 0, 0, 1, 0]))
    with pytest.raises(ValueError, match="method"):
        rot.project_col6(bad[:1], "qr")
    with pytest.raises(ValueError, match="floating-point"):
        rot.matrix_to_col6(torch.zeros(3, 3, dtype=torch.int64))
