"""`mof_core.rigid`: the rotation defect on Python floats equals NumPy's, and the checks built on
it accept rotations and refuse what is not one (noisy, reflected, scaled, non-finite)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mof_core.rigid import PYTHON_BATCH_LIMIT, all_finite, is_rotation, rotation_defect


def _numpy_defect(R: np.ndarray) -> tuple[float, float]:
    stack = R.reshape(-1, 3, 3)
    orth = np.abs(np.swapaxes(stack, -1, -2) @ stack - np.eye(3)).max()
    return float(orth), float(np.linalg.det(stack).min())


@pytest.mark.parametrize("n", [None, 1, 3, PYTHON_BATCH_LIMIT, PYTHON_BATCH_LIMIT + 1, 200])
def test_defect_equals_numpy_on_noisy_matrices(n: int | None) -> None:
    """Both routes (Python floats up to the batch limit, NumPy beyond) against NumPy's formula,
    on rotations perturbed by noise of many scales (non-SO(3) inputs) and on reflections."""
    rng = np.random.default_rng(0)
    for trial in range(40):
        shape = (3, 3) if n is None else (n, 3, 3)
        R = Rotation.random(1 if n is None else n, random_state=rng.integers(1 << 30)).as_matrix().reshape(shape)
        R = R + 10.0 ** rng.uniform(-12, -1) * rng.standard_normal(shape)
        if trial % 4 == 0:  # a reflection among them
            flat = R.reshape(-1, 3, 3)
            flat[rng.integers(len(flat)), :, 0] *= -1.0
        orth, det = rotation_defect(R)
        ref_orth, ref_det = _numpy_defect(R)
        assert orth == pytest.approx(ref_orth, rel=1e-9, abs=1e-15)
        assert det == pytest.approx(ref_det, rel=1e-9, abs=1e-15)


def test_exact_rotations_have_no_defect() -> None:
    R = Rotation.random(50, random_state=1).as_matrix()
    orth, det = rotation_defect(R)
    assert orth < 1e-14 and abs(det - 1.0) < 1e-14
    assert is_rotation(R, 1e-12)
    for r in R[:5]:
        assert is_rotation(r, 1e-12)


def test_what_is_not_a_rotation_is_refused() -> None:
    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    assert is_rotation(R, 1e-9)
    assert not is_rotation(R @ np.diag([1.0, 1.0, -1.0]), 1e-9)  # a reflection: orthonormal, det -1
    assert not is_rotation(1.001 * R, 1e-6)  # scaled
    assert is_rotation(R + 1e-8, 1e-6) and not is_rotation(R + 1e-5, 1e-6)  # the tolerance is the caller's
    for bad in (np.nan, np.inf, -np.inf):
        broken = R.copy()
        broken[1, 2] = bad
        assert not all_finite(broken)
        assert not is_rotation(broken, 1e-6)
        stack = np.stack([R, broken, R])  # NaN anywhere in a small stack is not skipped by max/min
        assert not is_rotation(stack, 1e-6)
        assert np.isnan(rotation_defect(np.stack([R, R]) * np.array([1.0, np.nan])[:, None, None])[0])


def test_wrong_shapes_and_empty_stacks() -> None:
    with pytest.raises(ValueError, match="3, 3"):
        rotation_defect(np.eye(4))
    with pytest.raises(ValueError, match="3, 3"):
        rotation_defect(np.zeros(3))
    assert rotation_defect(np.zeros((0, 3, 3))) == (0.0, 1.0)
