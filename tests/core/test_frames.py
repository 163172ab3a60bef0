"""Property tests of mof_core.frames: the operators 𝒯 and 𝐓 on clean and deliberately non-SO(3)
noisy states, agreement with Pinocchio's SE3, round trips, composition, the definitions of the
four frames, proprioception, the ortho-projection ablation, autograd, and bad input."""

from __future__ import annotations

import itertools

import numpy as np
import pinocchio as pin
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mof_core import frames as fr
from mof_core.action_space import ActionLayout
from mof_core.rotation import col6_to_matrix, matrix_to_col6

torch.set_num_threads(1)
SETTINGS = settings(max_examples=25, deadline=None)
LAYOUTS = {"20d": ActionLayout.bimanual(), "30d": ActionLayout.bimanual(6), "23d": ActionLayout.real()}
seeds = st.integers(0, 2**31 - 1)
layouts = st.sampled_from(list(LAYOUTS.values()))


def random_poses(rng: np.random.Generator, *shape: int, scale: float = 1.0) -> np.ndarray:
    n = int(np.prod(shape)) if shape else 1
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix()
    P[:, :3, 3] = scale * rng.normal(size=(n, 3))
    return P.reshape(*shape, 4, 4)


def noisy_states(rng: np.random.Generator, layout: ActionLayout, *shape: int) -> np.ndarray:
    """Deliberately non-SO(3): every channel standard normal, rotation columns included."""
    return rng.normal(size=(*shape, layout.dim))


def encode(layout: ActionLayout, left: np.ndarray, right: np.ndarray, grip: np.ndarray, look: np.ndarray | None = None):
    """Clean poses (..., 4, 4) → actions (..., dim)."""
    x = np.zeros((*left.shape[:-2], layout.dim))
    for arm, P in zip(layout.arms, (left, right)):
        x[..., arm.position] = P[..., :3, 3]
        x[..., arm.rot_col1] = P[..., :3, 0]
        x[..., arm.rot_col2] = P[..., :3, 1]
    x[..., list(layout.gripper_channels)] = grip
    if layout.points:
        x[..., layout.points[0].position] = look
    return x


def decode_pose(x: np.ndarray, arm) -> np.ndarray:  # type: ignore[no-untyped-def]
    P = np.tile(np.eye(4), (*x.shape[:-1], 1, 1))
    P[..., :3, :3] = col6_to_matrix(np.concatenate([x[..., arm.rot_col1], x[..., arm.rot_col2]], -1))
    P[..., :3, 3] = x[..., arm.position]
    return P


# ------------------------------------------------------------------ agreement with Pinocchio
@SETTINGS
@given(seeds, layouts)
def test_transform_state_of_clean_poses_agrees_with_pinocchio(seed: int, layout: ActionLayout) -> None:
    rng = np.random.default_rng(seed)
    H = 4
    left, right = random_poses(rng, H), random_poses(rng, H)
    look = rng.normal(size=(H, 3))
    grip = rng.uniform(size=(H, len(layout.gripper_channels)))
    x = encode(layout, left, right, grip, look)
    T = random_poses(rng, layout.n_transforms)
    y = fr.transform_state(x, T, layout)
    for i, (arm, P) in enumerate(zip(layout.arms, (left, right))):
        M = pin.SE3(T[i])
        for h in range(H):
            want = (M * pin.SE3(P[h])).homogeneous
            np.testing.assert_allclose(decode_pose(y[h], arm), want, atol=1e-10)
    np.testing.assert_array_equal(y[:, list(layout.gripper_channels)], grip)
    if layout.points:
        Mq = pin.SE3(T[-1])
        for h in range(H):
            np.testing.assert_allclose(y[h, layout.points[0].position], Mq.act(look[h]), atol=1e-12)


@SETTINGS
@given(seeds)
def test_invert_and_compose_agree_with_pinocchio(seed: int) -> None:
    rng = np.random.default_rng(seed)
    A, B = random_poses(rng, 5), random_poses(rng, 5)
    for i in range(5):
        np.testing.assert_allclose(fr.invert_transforms(A)[i], pin.SE3(A[i]).inverse().homogeneous, atol=1e-12)
        np.testing.assert_allclose(fr.compose_transforms(A, B)[i], (pin.SE3(A[i]) * pin.SE3(B[i])).homogeneous, atol=1e-12)
        p = rng.normal(size=3)
        np.testing.assert_allclose(fr.transform_points(p, A[i]), pin.SE3(A[i]).act(p), atol=1e-12)


# ------------------------------------------------------------------ exactness on noisy states
@SETTINGS
@given(seeds, layouts)
def test_round_trip_through_inverse_is_exact_on_noisy_states(seed: int, layout: ActionLayout) -> None:
    rng = np.random.default_rng(seed)
    x = noisy_states(rng, layout, 3, 16)
    T = random_poses(rng, 3, layout.n_transforms)
    Ti = fr.invert_transforms(T)
    np.testing.assert_allclose(fr.transform_state(fr.transform_state(x, T, layout), Ti, layout), x, atol=1e-12)
    np.testing.assert_allclose(fr.transform_noise(fr.transform_noise(x, T, layout), Ti, layout), x, atol=1e-12)


@SETTINGS
@given(seeds, layouts)
def test_composition_c_to_m_to_cprime_equals_c_to_cprime(seed: int, layout: ActionLayout) -> None:
    rng = np.random.default_rng(seed)
    x = noisy_states(rng, layout, 2, 8)
    ee_l, ee_r = random_poses(rng, 2), random_poses(rng, 2)
    c, m, c2 = (str(s) for s in rng.choice(fr.FRAME_NAMES, size=3))
    T_mc = fr.canonical_to_expert(c, m, ee_l, ee_r, layout)
    T_c2m = fr.canonical_to_expert(m, c2, ee_l, ee_r, layout)
    T_c2c = fr.canonical_to_expert(c, c2, ee_l, ee_r, layout)
    via = fr.transform_state(fr.transform_state(x, T_mc, layout), T_c2m, layout)
    np.testing.assert_allclose(via, fr.transform_state(x, T_c2c, layout), atol=1e-11)
    via_n = fr.transform_noise(fr.transform_noise(x, T_mc, layout), T_c2m, layout)
    np.testing.assert_allclose(via_n, fr.transform_noise(x, T_c2c, layout), atol=1e-11)


@SETTINGS
@given(seeds, layouts)
def test_noise_operator_is_the_linear_part_and_orthogonal(seed: int, layout: ActionLayout) -> None:
    """𝐓(ε) = 𝒯(x + ε) − 𝒯(x) (noise is a difference of states) and ‖𝐓ε‖ = ‖ε‖ per step."""
    rng = np.random.default_rng(seed)
    x, eps = noisy_states(rng, layout, 2, 8), noisy_states(rng, layout, 2, 8)
    T = random_poses(rng, 2, layout.n_transforms, scale=3.0)
    lhs = fr.transform_noise(eps, T, layout)
    rhs = fr.transform_state(x + eps, T, layout) - fr.transform_state(x, T, layout)
    np.testing.assert_allclose(lhs, rhs, atol=1e-11)
    np.testing.assert_allclose(np.linalg.norm(lhs, axis=-1), np.linalg.norm(eps, axis=-1), atol=1e-12)


def test_noise_operator_matrix_is_orthogonal_so_gaussian_noise_stays_isotropic() -> None:
    """The matrix A of 𝐓 (applied to the basis vectors, as `horizon` = dim steps) satisfies
    A Aᵀ = I: N(0, I) ↦ N(0, A Aᵀ) = N(0, I). Grippers map to themselves."""
    rng = np.random.default_rng(0)
    for layout in LAYOUTS.values():
        T = random_poses(rng, layout.n_transforms)
        A = fr.transform_noise(np.eye(layout.dim), T, layout).T  # column j = 𝐓(e_j)
        np.testing.assert_allclose(A @ A.T, np.eye(layout.dim), atol=1e-12)
        g = list(layout.gripper_channels)
        np.testing.assert_array_equal(A[np.ix_(g, g)], np.eye(len(g)))


def test_canonical_choice_does_not_change_any_expert_input() -> None:
    """Whatever the scheduler's frame c, expert m sees the same state: ᵐ𝒯_c(x_c) = x_m."""
    rng = np.random.default_rng(4)
    layout = ActionLayout.real()
    x_base = noisy_states(rng, layout, 3, 16)
    ee_l, ee_r = random_poses(rng, 3), random_poses(rng, 3)
    expected = {m: fr.action_to_frame(x_base, m, ee_l, ee_r, layout) for m in fr.FRAME_NAMES}
    for c, m in itertools.product(fr.FRAME_NAMES, repeat=2):
        T = fr.canonical_to_expert(c, m, ee_l, ee_r, layout)
        np.testing.assert_allclose(fr.transform_state(expected[c], T, layout), expected[m], atol=1e-11)


# ------------------------------------------------------------------ the frame family
def test_frame_definitions_from_current_ee_poses() -> None:
    """The current EE poses, written as one action step, read in each frame: left/right give the
    identity for their own arm; rel_traj gives the identity for both; base_rel keeps the base
    rotation with zero position; base changes nothing. The look-at point follows App. C."""
    rng = np.random.default_rng(5)
    layout = ActionLayout.real()
    ee_l, ee_r = random_poses(rng, 4), random_poses(rng, 4)
    look = rng.normal(size=(4, 3))
    x = encode(layout, ee_l[:, None], ee_r[:, None], rng.uniform(size=(4, 1, 2)), look[:, None])
    L, R = layout.arms
    ident6 = np.array([1.0, 0, 0, 0, 1, 0])

    def col6(y, arm):  # type: ignore[no-untyped-def]
        return np.concatenate([y[..., arm.rot_col1], y[..., arm.rot_col2]], -1)

    y = {m: fr.action_to_frame(x, m, ee_l, ee_r, layout) for m in fr.FRAME_NAMES}
    np.testing.assert_allclose(y["base"], x)
    for arm in (L, R):
        np.testing.assert_allclose(y["rel_traj"][..., arm.position], 0, atol=1e-12)
        np.testing.assert_allclose(col6(y["rel_traj"], arm), np.broadcast_to(ident6, (4, 1, 6)), atol=1e-12)
        np.testing.assert_allclose(y["base_rel"][..., arm.position], 0, atol=1e-12)
        np.testing.assert_allclose(col6(y["base_rel"], arm), col6(x, arm), atol=1e-12)
    np.testing.assert_allclose(y["left"][..., L.position], 0, atol=1e-12)
    np.testing.assert_allclose(col6(y["left"], L), np.broadcast_to(ident6, (4, 1, 6)), atol=1e-12)
    np.testing.assert_allclose(y["right"][..., R.position], 0, atol=1e-12)
    # the right hand seen from the left frame is ᵇT_l⁻¹ ᵇT_r
    rel = np.linalg.inv(ee_l) @ ee_r
    np.testing.assert_allclose(decode_pose(y["left"][:, 0], R), rel, atol=1e-10)
    pt = layout.points[0].position
    np.testing.assert_allclose(y["rel_traj"][..., pt], y["left"][..., pt], atol=1e-12)
    np.testing.assert_allclose(y["base_rel"][..., pt], x[..., pt], atol=1e-12)
    np.testing.assert_allclose(y["right"][:, 0, pt], fr.transform_points(look, np.linalg.inv(ee_r)), atol=1e-10)


def test_frame_transforms_shapes_and_stacking() -> None:
    rng = np.random.default_rng(6)
    ee_l, ee_r = random_poses(rng, 3), random_poses(rng, 3)
    assert fr.frame_transforms("left", ee_l, ee_r).shape == (3, 2, 4, 4)
    assert fr.frame_transforms("left", ee_l, ee_r, ActionLayout.real()).shape == (3, 3, 4, 4)
    layout = ActionLayout.bimanual()
    Ts = fr.stack_expert_transforms(fr.PAPER_CANONICAL, fr.PAPER_EXPERTS, ee_l, ee_r, layout)
    assert Ts.shape == (4, 3, 2, 4, 4)
    x = noisy_states(rng, layout, 3, 16)
    ys = fr.transform_state(x, Ts, layout)
    assert ys.shape == (4, 3, 16, 20)
    for e, m in enumerate(fr.PAPER_EXPERTS):
        np.testing.assert_allclose(ys[e], fr.transform_state(x, fr.canonical_to_expert("base_rel", m, ee_l, ee_r, layout), layout))
    np.testing.assert_allclose(fr.canonical_to_expert("left", "left", ee_l, ee_r), np.broadcast_to(np.eye(4), (3, 2, 4, 4)))


# ------------------------------------------------------------------ numpy / torch, dtypes, autograd
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_matches_numpy(dtype: torch.dtype) -> None:
    rng = np.random.default_rng(7)
    layout = ActionLayout.real()
    x = noisy_states(rng, layout, 2, 16)
    ee_l, ee_r = random_poses(rng, 2), random_poses(rng, 2)
    T = fr.canonical_to_expert("base_rel", "rel_traj", ee_l, ee_r, layout)
    tx, tT = torch.tensor(x, dtype=dtype), torch.tensor(T, dtype=dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for op in (fr.transform_state, fr.transform_noise):
        out = op(tx, tT, layout)
        assert isinstance(out, torch.Tensor) and out.dtype == dtype
        np.testing.assert_allclose(out.numpy(), op(x, T, layout), atol=tol)
    tT2 = fr.canonical_to_expert("base_rel", "rel_traj", torch.tensor(ee_l, dtype=dtype), torch.tensor(ee_r, dtype=dtype), layout)
    np.testing.assert_allclose(tT2.numpy(), T, atol=tol)
    x32 = fr.transform_state(x.astype(np.float32), T.astype(np.float32), layout)
    assert x32.dtype == np.float32


def test_autograd_flows_to_states_and_ee_poses() -> None:
    rng = np.random.default_rng(8)
    layout = ActionLayout.real()
    x = torch.tensor(noisy_states(rng, layout, 1, 4), requires_grad=True)
    T = torch.tensor(random_poses(rng, 1, 3))
    assert torch.autograd.gradcheck(lambda v: fr.transform_state(v, T, layout), (x,))
    assert torch.autograd.gradcheck(lambda v: fr.transform_noise(v, T, layout), (x,))
    Tg = T.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda M: fr.transform_state(x.detach(), M, layout, validate=False), (Tg,))
    # gradients reach the EE poses through frame construction (validation off: gradcheck perturbs
    # the poses off SE(3))
    ee_l = torch.tensor(random_poses(rng, 1), requires_grad=True)
    ee_r = torch.tensor(random_poses(rng, 1))
    out = fr.transform_state(x, fr.canonical_to_expert("base_rel", "rel_traj", ee_l, ee_r, layout, validate=False), layout,
                             validate=False)
    out.square().sum().backward()
    assert ee_l.grad is not None and float(ee_l.grad.abs().sum()) > 0 and x.grad is not None


def test_inputs_are_not_modified() -> None:
    rng = np.random.default_rng(9)
    layout = ActionLayout.real()
    x = noisy_states(rng, layout, 2, 8)
    T = random_poses(rng, 2, 3)
    x0, T0 = x.copy(), T.copy()
    fr.transform_state(x, T, layout)
    fr.transform_noise(x, T, layout)
    fr.project_rotation_columns(x, layout)
    np.testing.assert_array_equal(x, x0)
    np.testing.assert_array_equal(T, T0)


# ------------------------------------------------------------------ the ortho-projection ablation
def test_ortho_projection_ablation_is_lossy_and_exact_path_is_not() -> None:
    rng = np.random.default_rng(10)
    layout = ActionLayout.real()
    x = noisy_states(rng, layout, 2, 16)
    p = fr.project_rotation_columns(x, layout)
    for arm in layout.arms:
        c1, c2 = p[..., arm.rot_col1], p[..., arm.rot_col2]
        np.testing.assert_allclose(np.linalg.norm(c1, axis=-1), 1, atol=1e-12)
        np.testing.assert_allclose((c1 * c2).sum(-1), 0, atol=1e-12)
    keep = [i for i in range(layout.dim) if i not in {c for a in layout.arms for s in a.rotation for c in range(s.start, s.stop)}]
    np.testing.assert_array_equal(p[..., keep], x[..., keep])
    T = random_poses(rng, 2, 3)
    back = fr.transform_state(fr.transform_state(p, T, layout), fr.invert_transforms(T), layout)
    assert np.abs(back - x).max() > 0.1  # projecting replaced the diffusion state
    exact = fr.transform_state(fr.transform_state(x, T, layout), fr.invert_transforms(T), layout)
    np.testing.assert_allclose(exact, x, atol=1e-12)
    # on clean poses the projection is the identity (and Gram-Schmidt agrees)
    clean = encode(ActionLayout.bimanual(), random_poses(rng, 5), random_poses(rng, 5), rng.uniform(size=(5, 2)))
    for method in ("svd", "gram_schmidt"):
        np.testing.assert_allclose(fr.project_rotation_columns(clean[:, None], ActionLayout.bimanual(), method), clean[:, None], atol=1e-12)


# ------------------------------------------------------------------ proprioception
def test_express_proprio_in_each_frame() -> None:
    rng = np.random.default_rng(11)
    B, To = 3, 2
    ee_l, ee_r = random_poses(rng, B, To), random_poses(rng, B, To)
    base, head = random_poses(rng, B, To), random_poses(rng, B, To)
    grip = rng.uniform(size=(B, To, 2))
    out = fr.express_proprio("left", ee_l, ee_r, grip, base, head)
    np.testing.assert_allclose(out["ee_left"][:, -1], np.broadcast_to(np.eye(4), (B, 4, 4)), atol=1e-12)
    Tl = np.linalg.inv(ee_l[:, -1])
    A = np.linalg.inv(base[:, -1:]) @ base  # each step's base frame in the newest one
    np.testing.assert_allclose(out["ee_right"], Tl[:, None] @ A @ ee_r, atol=1e-10)
    np.testing.assert_allclose(out["base_pose"][:, -1], Tl, atol=1e-10)  # newest base motion is the identity
    np.testing.assert_allclose(out["base_pose"][:, 0], Tl @ np.linalg.inv(base[:, -1]) @ base[:, 0], atol=1e-10)
    np.testing.assert_allclose(out["head_pose"], Tl[:, None] @ A @ head, atol=1e-10)
    no_odom = fr.express_proprio("left", ee_l, ee_r)  # without odometry the base is taken as fixed
    np.testing.assert_allclose(no_odom["ee_right"], Tl[:, None] @ ee_r, atol=1e-10)
    np.testing.assert_array_equal(out["gripper"], grip)
    for m in ("base", "base_rel", "rel_traj"):  # App. B.2: these share the base-frame features
        o = fr.express_proprio(m, ee_l, ee_r)
        np.testing.assert_allclose(o["ee_left"], ee_l, atol=1e-12)
    o = fr.express_proprio("rel_traj", ee_l, ee_r, base_pose=base, proprio_frame="left")
    np.testing.assert_allclose(o["ee_right"], out["ee_right"], atol=1e-12)
    vec = fr.proprio_vector(out, ("ee_left", "ee_right", "gripper", "base_pose"))
    assert vec.shape == (B, To, 9 + 9 + 2 + 9)
    np.testing.assert_allclose(vec[..., 9:12], out["ee_right"][..., :3, 3])
    np.testing.assert_allclose(vec[..., 12:18], matrix_to_col6(out["ee_right"][..., :3, :3]))
    tout = fr.express_proprio("right", torch.tensor(ee_l), torch.tensor(ee_r), torch.tensor(grip))
    np.testing.assert_allclose(tout["ee_left"].numpy(), fr.express_proprio("right", ee_l, ee_r)["ee_left"], atol=1e-12)


# ------------------------------------------------------------------ bad input
def test_rigidity_tolerance_accepts_float32_rounding_and_refuses_small_scales() -> None:
    rng = np.random.default_rng(13)
    P = random_poses(rng, 50)
    fr.check_rigid(P.astype(np.float32).astype(np.float64), "P")  # a float32 store, read as float64
    fr.check_rigid(torch.tensor(P, dtype=torch.float32), "P")
    for dtype in (np.float64, np.float32):
        Q = P.astype(dtype)
        Q[7, :3, :3] *= 1 + 1e-3
        with pytest.raises(ValueError, match="P is not rigid"):
            fr.check_rigid(Q, "P")


def test_bad_input_raises_clear_errors() -> None:
    rng = np.random.default_rng(12)
    layout = ActionLayout.bimanual()
    x = noisy_states(rng, layout, 2, 8)
    T = random_poses(rng, 2, 2)
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., horizon, 20\)"):
        fr.transform_state(x[..., :19], T, layout)
    with pytest.raises(ValueError, match=r"T must have shape \(\.\.\., 2, 4, 4\)"):
        fr.transform_state(x, T[:, :1], layout)
    with pytest.raises(ValueError, match="plus one for the point"):
        fr.transform_state(noisy_states(rng, ActionLayout.real(), 2, 8), T, ActionLayout.real())
    bad = x.copy()
    bad[1, 3, 4] = np.nan
    with pytest.raises(ValueError, match="x contains NaN"):
        fr.transform_state(bad, T, layout)
    with pytest.raises(ValueError, match="eps contains NaN"):
        fr.transform_noise(bad, T, layout)
    scaled = T.copy()
    scaled[0, 1, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="T is not rigid"):
        fr.transform_state(x, scaled, layout)
    reflected = T.copy()
    reflected[0, 0, :3, 0] *= -1
    with pytest.raises(ValueError, match="reflection"):
        fr.transform_noise(x, reflected, layout)
    lastrow = T.copy()
    lastrow[1, 0, 3, 0] = 0.5
    with pytest.raises(ValueError, match="not homogeneous"):
        fr.transform_state(x, lastrow, layout)
    nanT = T.copy()
    nanT[0, 0, 0, 3] = np.inf
    with pytest.raises(ValueError, match="T contains NaN or inf"):
        fr.transform_state(x, nanT, layout)
    with pytest.raises(ValueError, match="do not broadcast"):
        fr.transform_state(noisy_states(rng, layout, 3, 8), T, layout)
    with pytest.raises(ValueError, match="both be numpy arrays or both torch"):
        fr.transform_state(torch.tensor(x), T, layout)
    ee = random_poses(rng, 2)
    with pytest.raises(ValueError, match="unknown frame 'world'"):
        fr.frame_transforms("world", ee, ee)
    bad_ee = ee.copy()
    bad_ee[0, :3, :3] *= 2
    with pytest.raises(ValueError, match="ee_right is not rigid"):
        fr.canonical_to_expert("base_rel", "left", ee, bad_ee)
    with pytest.raises(ValueError, match="ee_left must have shape"):
        fr.express_proprio("left", ee[:, :3], ee)
    with pytest.raises(ValueError, match="proprio_frame"):
        fr.express_proprio("left", ee[None], ee[None], proprio_frame="rel_traj")
    with pytest.raises(KeyError, match="no 'base_pose'"):
        fr.proprio_vector(fr.express_proprio("left", ee[None], ee[None]), ("base_pose",))


# ------------------------------------------------------------------ moving base, objects
def _se3(yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    P = np.eye(4)
    P[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    P[:3, 3] = t
    return P


def test_world_fixed_ee_and_object_show_no_motion_while_the_base_moves() -> None:
    # The base drives 10 cm and turns 5° between the two observation steps; the EEs and an object
    # stay put in the world. Each step's poses are in that step's own base frame (as stored).
    rng = np.random.default_rng(21)
    base = np.stack([_se3(0.3, (1.0, 2.0, 0.0)), _se3(0.3 + np.deg2rad(5.0), (1.0 + 0.1 * np.cos(0.3), 2.0 + 0.1 * np.sin(0.3), 0.0))])
    world_l, world_r, world_obj = random_poses(rng, 3)
    in_step_base = lambda W: np.stack([np.linalg.inv(b) @ W for b in base])  # noqa: E731
    ee_l, ee_r, obj = in_step_base(world_l), in_step_base(world_r), in_step_base(world_obj)
    for m in fr.FRAME_NAMES:
        out = fr.express_proprio(m, ee_l, ee_r, base_pose=base)
        for k in ("ee_left", "ee_right"):
            np.testing.assert_allclose(out[k][0], out[k][1], atol=1e-12)
    aligned_obj = fr.base_motion_to_newest(base) @ obj
    np.testing.assert_allclose(aligned_obj[0], aligned_obj[1], atol=1e-12)
    # without the odometry the same history would show the base's motion as arm motion
    blind = fr.express_proprio("base", ee_l, ee_r)["ee_left"]
    shift = np.linalg.norm(blind[0, :3, 3] - blind[1, :3, 3])
    angle = np.rad2deg(Rotation.from_matrix(blind[0, :3, :3].T @ blind[1, :3, :3]).magnitude())
    assert shift > 0.05 and abs(angle - 5.0) < 1e-9


@pytest.mark.parametrize("frame", fr.FRAME_NAMES)
def test_express_objects_agrees_with_pinocchio(frame: str) -> None:
    rng = np.random.default_rng(22)
    B, K = 4, 3
    ee_l, ee_r, objects = random_poses(rng, B), random_poses(rng, B), random_poses(rng, B, K)
    got = fr.express_objects(frame, ee_l, ee_r, objects)
    assert got.shape == (B, 2, K, 4, 4)
    for b in range(B):
        hands = (pin.SE3(ee_l[b]), pin.SE3(ee_r[b]))
        for a in range(2):
            if frame == "base":
                view = pin.SE3.Identity()
            elif frame in ("left", "right"):
                view = hands[0 if frame == "left" else 1].inverse()
            elif frame == "base_rel":
                view = pin.SE3(np.eye(3), -hands[a].translation)
            else:  # rel_traj
                view = hands[a].inverse()
            for k in range(K):
                np.testing.assert_allclose(got[b, a, k], (view * pin.SE3(objects[b, k])).homogeneous, atol=1e-12)
    tgot = fr.express_objects(frame, torch.tensor(ee_l), torch.tensor(ee_r), torch.tensor(objects))
    np.testing.assert_allclose(tgot.numpy(), got, atol=1e-12)
    with pytest.raises(ValueError, match="objects must have shape"):
        fr.express_objects(frame, ee_l, ee_r, objects[:2])
    bad = objects.copy()
    bad[0, 0, 0, 0] = 2.0
    with pytest.raises(ValueError, match="objects is not rigid"):
        fr.express_objects(frame, ee_l, ee_r, bad)
