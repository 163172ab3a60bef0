"""Tests of mof_core.normalizer: fitting, round trips, commutation of normalization with the frame
operators (exact, in normalized space), isotropy of transformed noise, the fused-noise identity
MoF's training rests on, persistence (safetensors + JSON), and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mof_core import frames as fr
from mof_core.action_space import ActionLayout
from mof_core.normalizer import FrameNormalizer, NormalizedFrameOps

torch.set_num_threads(1)
SETTINGS = settings(max_examples=20, deadline=None)
seeds = st.integers(0, 2**31 - 1)
layouts = st.sampled_from([ActionLayout.bimanual(), ActionLayout.bimanual(6), ActionLayout.real()])
EXPERTS = fr.PAPER_EXPERTS


def random_poses(rng: np.random.Generator, n: int, scale: float = 0.5) -> np.ndarray:
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix()
    P[:, :3, 3] = scale * rng.normal(size=(n, 3)) + np.array([0.4, 0.0, 0.9])
    return P


def dataset(rng: np.random.Generator, layout: ActionLayout, n: int = 64, horizon: int = 16):
    """Chunks of plausible actions in the base frame: positions near the current EE positions,
    rotation columns of real rotations, grippers in [0, 1], look-at point ahead of the robot."""
    ee_l, ee_r = random_poses(rng, n), random_poses(rng, n)
    x = np.zeros((n, horizon, layout.dim))
    for arm, ee in zip(layout.arms, (ee_l, ee_r)):
        x[..., arm.position] = ee[:, None, :3, 3] + 0.1 * rng.normal(size=(n, horizon, 3)).cumsum(1)
        R = Rotation.random(n * horizon, random_state=int(rng.integers(2**31))).as_matrix().reshape(n, horizon, 3, 3)
        x[..., arm.rot_col1], x[..., arm.rot_col2] = R[..., :, 0], R[..., :, 1]
    x[..., list(layout.gripper_channels)] = rng.uniform(size=(n, horizon, len(layout.gripper_channels)))
    for pt in layout.points:
        x[..., pt.position] = np.array([1.2, 0.0, 0.8]) + 0.3 * rng.normal(size=(n, horizon, 3))
    return x, ee_l, ee_r


def fitted(seed: int, layout: ActionLayout, mode: str = "per_frame", canonical: str | None = None):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    x, ee_l, ee_r = dataset(rng, layout)
    nz = FrameNormalizer.fit_from_chunks(layout, x, ee_l, ee_r, EXPERTS, position_scale_mode=mode, canonical=canonical)
    return rng, x, ee_l, ee_r, nz


# ------------------------------------------------------------------ fitting
def test_fit_puts_every_frame_in_unit_box_with_isotropic_scale() -> None:
    layout = ActionLayout.real()
    _, x, ee_l, ee_r, nz = fitted(0, layout)
    assert set(nz.frames) == set(EXPERTS)
    for m in EXPERTS:
        xn = nz.normalize(fr.action_to_frame(x, m, ee_l, ee_r, layout), m)
        pos = np.concatenate([xn[..., s] for s in layout.position_groups], -1)
        assert np.abs(pos).max() <= 1 + 1e-9
        assert np.isclose(np.abs(pos).max(), 1.0)  # s_m is the largest half-range: one axis touches ±1
        g = xn[..., list(layout.gripper_channels)]
        assert np.abs(g).max() <= 1 + 1e-9
        for a in layout.arms:  # rotation columns untouched
            np.testing.assert_array_equal(xn[..., a.rot_col1], fr.action_to_frame(x, m, ee_l, ee_r, layout)[..., a.rot_col1])
    # rel_traj / base_rel positions are more compact than the left frame's
    assert nz.position_scale["base_rel"] < nz.position_scale["left"]


def test_fit_from_frame_dict_matches_fit_from_chunks() -> None:
    layout = ActionLayout.bimanual()
    _, x, ee_l, ee_r, nz = fitted(1, layout)
    by_frame = {m: fr.action_to_frame(x, m, ee_l, ee_r, layout) for m in EXPERTS}
    nz2 = FrameNormalizer.fit(layout, by_frame)
    for m in EXPERTS:
        assert np.isclose(nz.position_scale[m], nz2.position_scale[m])
        np.testing.assert_allclose(nz.position_offset[m], nz2.position_offset[m], atol=1e-12)
    np.testing.assert_allclose(nz.gripper_scale, nz2.gripper_scale)
    small = FrameNormalizer.fit_from_chunks(layout, x, ee_l, ee_r, EXPERTS, batch_size=7)  # streamed in batches
    assert small.position_scale == pytest.approx(nz.position_scale)


def test_constant_channels_get_safe_scales() -> None:
    layout = ActionLayout.bimanual()
    x = np.zeros((4, 8, 20))
    x[..., 3] = x[..., 7] = x[..., 12] = x[..., 16] = 1.0
    nz = FrameNormalizer.fit(layout, {"base": x})
    assert nz.position_scale["base"] == pytest.approx(1e-2)
    np.testing.assert_array_equal(nz.gripper_scale, [1.0, 1.0])
    np.testing.assert_allclose(nz.unnormalize(nz.normalize(x, "base"), "base"), x, atol=1e-12)


@SETTINGS
@given(seeds, layouts)
def test_normalize_round_trip(seed: int, layout: ActionLayout) -> None:
    rng, *_, nz = fitted(seed, layout)
    y = rng.normal(size=(3, 16, layout.dim))
    for m in EXPERTS:
        np.testing.assert_allclose(nz.unnormalize(nz.normalize(y, m), m), y, atol=1e-12)
        t = torch.tensor(y, dtype=torch.float32)
        np.testing.assert_allclose(nz.normalize(t, m).numpy(), nz.normalize(y, m), atol=1e-4)


# ------------------------------------------------------------------ exactness in normalized space
@SETTINGS
@given(seeds, layouts, st.sampled_from(fr.FRAME_NAMES[1:]), st.sampled_from(["per_frame", "shared", "canonical"]))
def test_normalization_commutes_with_the_transforms(seed: int, layout: ActionLayout, canonical: str, mode: str) -> None:
    """ops.state_to_expert = N_m ∘ 𝒯 ∘ N_c⁻¹ and ops.noise_to_expert(ε̃) = the difference of two
    normalized states, on noisy (non-SO(3)) states; the *_to_canonical maps invert them."""
    rng, _, ee_l, ee_r, nz = fitted(seed, layout, mode, canonical if mode == "canonical" else None)
    ops = NormalizedFrameOps(nz, canonical)
    xc = rng.normal(size=(5, 16, layout.dim))
    eps = rng.normal(size=(5, 16, layout.dim))
    B = 5
    ee_l, ee_r = ee_l[:B], ee_r[:B]
    for m in EXPERTS:
        T = fr.canonical_to_expert(canonical, m, ee_l, ee_r, layout)
        want = nz.normalize(fr.transform_state(nz.unnormalize(xc, canonical), T, layout), m)
        got = ops.state_to_expert(xc, T, m)
        np.testing.assert_allclose(got, want, atol=1e-11)
        np.testing.assert_allclose(ops.state_to_canonical(got, T, m), xc, atol=1e-11)
        en = ops.noise_to_expert(eps, T, m)
        np.testing.assert_allclose(en, ops.state_to_expert(xc + eps, T, m) - got, atol=1e-11)
        np.testing.assert_allclose(ops.noise_to_canonical(en, T, m), eps, atol=1e-11)


def test_position_scale_modes() -> None:
    """per_frame: each frame's own half-range; shared: the largest of them in every frame;
    canonical: the canonical frame's own one in every frame, so the canonical data fill [−1, 1]
    exactly as in a single-frame fit of that frame (same offsets, same scale)."""
    from mof_core.normalizer import POSITION_SCALE_MODES
    from mof_core.train.config import POSITION_SCALE_MODES as CONFIG_MODES

    assert CONFIG_MODES == POSITION_SCALE_MODES
    layout = ActionLayout.bimanual()
    *_, own = fitted(4, layout, "per_frame")
    *_, shared = fitted(4, layout, "shared")
    assert len({round(v, 12) for v in own.position_scale.values()}) == len(EXPERTS)  # they differ here
    for c in EXPERTS:
        _, x, ee_l, ee_r, nz = fitted(4, layout, "canonical", c)
        single = FrameNormalizer.fit_from_chunks(layout, x, ee_l, ee_r, [c])
        for m in EXPERTS:
            assert nz.position_scale[m] == own.position_scale[c] == single.position_scale[c]
            assert shared.position_scale[m] == max(own.position_scale.values())
            np.testing.assert_array_equal(nz.position_offset[m], own.position_offset[m])  # offsets stay per frame
        xc = nz.normalize(fr.action_to_frame(x, c, ee_l, ee_r, layout), c)
        np.testing.assert_allclose(xc, single.normalize(fr.action_to_frame(x, c, ee_l, ee_r, layout), c), atol=1e-12)
    with pytest.raises(ValueError, match="needs canonical"):
        fitted(4, layout, "canonical")
    with pytest.raises(ValueError, match="needs canonical"):
        FrameNormalizer.fit_from_chunks(layout, x, ee_l, ee_r, ["left", "right"], position_scale_mode="canonical",
                                        canonical="base_rel")
    with pytest.raises(ValueError, match="position_scale_mode"):
        fitted(4, layout, "per_axis")


def test_normalized_noise_operator_is_isotropic_per_vector() -> None:
    """The matrix A of the normalized noise map satisfies A Aᵀ = diag(k² on positions, 1 elsewhere),
    k = s_c/s_m: N(0, I) stays isotropic within every 3-vector; with a shared scale A is orthogonal."""
    layout = ActionLayout.real()
    for mode in ("per_frame", "shared", "canonical"):
        _, _, ee_l, ee_r, nz = fitted(2, layout, mode, "base_rel" if mode == "canonical" else None)
        ops = NormalizedFrameOps(nz, "base_rel")
        for m in EXPERTS:
            T = fr.canonical_to_expert("base_rel", m, ee_l[0], ee_r[0], layout)
            A = ops.noise_to_expert(np.eye(layout.dim), T, m).T
            k = nz.position_scale["base_rel"] / nz.position_scale[m]
            d = np.ones(layout.dim)
            for s in layout.position_groups:
                d[s] = k**2
            np.testing.assert_allclose(A @ A.T, np.diag(d), atol=1e-12)
            if mode != "per_frame":
                np.testing.assert_allclose(A @ A.T, np.eye(layout.dim), atol=1e-12)


def test_fused_prediction_of_perfect_experts_is_the_canonical_noise() -> None:
    """MoF's identity (Eq. 1-2): if every expert predicts exactly its frame's noise 𝐓̃(ε̃_c), the
    fused canonical prediction Σ w_m 𝐓̃⁻¹(·) is ε̃_c for any weights summing to 1 (torch, stacked)."""
    layout = ActionLayout.bimanual()
    rng, _, ee_l, ee_r, nz = fitted(3, layout)
    ops = NormalizedFrameOps(nz, "base_rel")
    B = 4
    Ts = torch.tensor(fr.stack_expert_transforms("base_rel", EXPERTS, ee_l[:B], ee_r[:B], layout))
    eps_c = torch.tensor(rng.normal(size=(B, 16, 20)))
    per_expert = ops.noises_to_experts(eps_c, Ts, EXPERTS)  # the targets of the auxiliary loss
    assert per_expert.shape == (4, B, 16, 20)
    back = ops.noises_to_canonical(per_expert, Ts, EXPERTS)
    w = torch.softmax(torch.tensor(rng.normal(size=(4, B))), dim=0)[..., None, None]
    torch.testing.assert_close((w * back).sum(0), eps_c, atol=1e-11, rtol=0)
    # the stacked forms equal the single-expert forms
    for e, m in enumerate(EXPERTS):
        torch.testing.assert_close(per_expert[e], ops.noise_to_expert(eps_c, Ts[e], m))
        torch.testing.assert_close(ops.states_to_experts(eps_c, Ts, EXPERTS)[e], ops.state_to_expert(eps_c, Ts[e], m))
    torch.testing.assert_close(ops.states_to_canonical(ops.states_to_experts(eps_c, Ts, EXPERTS), Ts, EXPERTS),
                               eps_c.expand(4, -1, -1, -1), atol=1e-11, rtol=0)


def test_plan_equals_the_ops_and_validates_once() -> None:
    layout = ActionLayout.real()
    _, _, ee_l, ee_r, nz = fitted(7, layout)
    ops = NormalizedFrameOps(nz, "base_rel")
    Ts = torch.tensor(fr.stack_expert_transforms("base_rel", EXPERTS, ee_l[:2], ee_r[:2], layout), dtype=torch.float32)
    plan = ops.plan(Ts, EXPERTS)
    x = torch.randn(2, 16, layout.dim)
    eps_e = torch.randn(4, 2, 16, layout.dim)
    torch.testing.assert_close(plan.states_to_experts(x), ops.states_to_experts(x, Ts, EXPERTS))
    torch.testing.assert_close(plan.noises_to_experts(x), ops.noises_to_experts(x, Ts, EXPERTS))
    torch.testing.assert_close(plan.noises_to_canonical(eps_e), ops.noises_to_canonical(eps_e, Ts, EXPERTS))
    torch.testing.assert_close(plan.states_to_canonical(plan.states_to_experts(x)), x.expand(4, -1, -1, -1),
                               atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="E=3"):
        ops.plan(Ts, EXPERTS[:3])
    bad = Ts.clone()
    bad[1, 0, 0, :3, :3] *= 2
    with pytest.raises(ValueError, match="T is not rigid"):
        ops.plan(bad, EXPERTS)


def test_normalized_ops_autograd_and_float32() -> None:
    layout = ActionLayout.real()
    rng, _, ee_l, ee_r, nz = fitted(4, layout)
    ops = NormalizedFrameOps(nz, "base_rel")
    T = torch.tensor(fr.canonical_to_expert("base_rel", "left", ee_l[:1], ee_r[:1], layout))
    x = torch.tensor(rng.normal(size=(1, 4, layout.dim)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: ops.state_to_expert(v, T, "left"), (x,))
    assert torch.autograd.gradcheck(lambda v: ops.noise_to_canonical(v, T, "left"), (x,))
    out32 = ops.state_to_expert(x.detach().float(), T.float(), "left")
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), ops.state_to_expert(x.detach(), T, "left"), atol=1e-4, rtol=0)


# ------------------------------------------------------------------ persistence
def test_save_load_and_dict_round_trips(tmp_path) -> None:  # type: ignore[no-untyped-def]
    layout = ActionLayout.real()
    rng, *_, nz = fitted(5, layout)
    y = rng.normal(size=(2, 16, layout.dim))
    path = tmp_path / "normalizer.safetensors"
    nz.save(path)
    variants = [
        FrameNormalizer.load(path),
        FrameNormalizer.from_dict(json.loads(json.dumps(nz.to_dict()))),
        FrameNormalizer.from_state_dict(layout, nz.state_dict()),
    ]
    blank = FrameNormalizer(layout, dict.fromkeys(EXPERTS, 1.0), {m: np.zeros((3, 3)) for m in EXPERTS}, np.zeros(2), np.ones(2))
    blank.normalize(y, "left")  # fills its cache; load_state_dict must clear it
    blank.load_state_dict(nz.state_dict())
    variants.append(blank)
    for other in variants:
        assert other == nz
        assert other.layout == layout
        for m in EXPERTS:
            np.testing.assert_array_equal(other.normalize(y, m), nz.normalize(y, m))
    assert all(t.dtype == torch.float64 for t in nz.state_dict().values())


def test_bad_input_raises_clear_errors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    layout = ActionLayout.bimanual()
    _, x, ee_l, ee_r, nz = fitted(6, layout)
    with pytest.raises(ValueError, match="no frame 'base'"):
        nz.normalize(x, "base")
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 20\)"):
        nz.normalize(x[..., :5], "left")
    bad = x.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="x contains NaN"):
        nz.unnormalize(bad, "left")
    with pytest.raises(ValueError, match=r"actions_by_frame\['left'\] contains NaN"):
        FrameNormalizer.fit(layout, {"left": bad})
    with pytest.raises(ValueError, match="position_scale\\['left'\\] must be finite and > 0"):
        FrameNormalizer(layout, {"left": 0.0}, {"left": np.zeros((2, 3))}, np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match="shape \\(2, 3\\)"):
        FrameNormalizer(layout, {"left": 1.0}, {"left": np.zeros((3, 3))}, np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match="unknown frame 'world'"):
        FrameNormalizer(layout, {"world": 1.0}, {"world": np.zeros((2, 3))}, np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match="gripper_scale must be > 0"):
        FrameNormalizer(layout, {"left": 1.0}, {"left": np.zeros((2, 3))}, np.zeros(2), np.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="canonical frame 'base'"):
        NormalizedFrameOps(nz, "base")
    ops = NormalizedFrameOps(nz, "base_rel")
    T = fr.canonical_to_expert("base_rel", "left", ee_l, ee_r)
    scaled = T.copy()
    scaled[..., :3, :3] *= 1.5
    with pytest.raises(ValueError, match="T is not rigid"):
        ops.state_to_expert(x, scaled, "left")
    with pytest.raises(ValueError, match="no frame 'base'"):
        ops.noise_to_expert(x, T, "base")
    Ts = fr.stack_expert_transforms("base_rel", EXPERTS, ee_l, ee_r)
    with pytest.raises(ValueError, match="4 stacked transforms for 3 experts"):
        ops.states_to_experts(x, Ts, EXPERTS[:3])
    before = nz.to_dict()
    broken = nz.state_dict()
    broken["position_scale.left"] = torch.tensor([-1.0], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"position_scale\['left'\]"):
        nz.load_state_dict(broken)
    del broken["gripper_scale"]
    with pytest.raises(ValueError, match="missing 'gripper_scale'"):
        nz.load_state_dict(broken)
    assert nz.to_dict() == before  # a failed load changes nothing
    assert nz != FrameNormalizer.fit(layout, {"left": x})
    with pytest.raises(ValueError, match="schema_version"):
        FrameNormalizer.from_dict({**nz.to_dict(), "schema_version": 99})
    with pytest.raises(ValueError, match="position_scale_mode"):
        FrameNormalizer.fit(layout, {"left": x}, position_scale_mode="per_axis")
    from safetensors.torch import save_file

    other = tmp_path / "weights.safetensors"
    save_file({"w": torch.zeros(2)}, str(other))
    with pytest.raises(ValueError, match="not a FrameNormalizer file"):
        FrameNormalizer.load(other)
