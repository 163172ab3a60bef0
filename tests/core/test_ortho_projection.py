"""The "w/ Ortho Proj" ablation (Table 3): the Gram-Schmidt projection of the rotation columns,
the authors' version in the policy (state and expert noise), this project's SVD state version,
and configs / checkpoints that stored the ablation as a boolean."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mof_core import frames as fr
from mof_core.action_space import ActionLayout
from mof_core.normalizer import ExpertFramePlan, FrameNormalizer
from mof_core.policy import PolicyConfig, build_policy, preset
from mof_core.policy.config import ORTHO_PROJECTIONS, with_variant
from mof_core.policy.mof import DenoisingTerms, MoFPolicy
from mof_core.rotation import col6_to_matrix
from mof_core.train.checkpoint import CONFIG_FILE, TrainState, config_sha256, load_checkpoint, save_checkpoint
from mof_core.train.config import RunConfig
from tests.core.policy_helpers import fit_normalizer, make_batch, obs_of, random_poses

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SETTINGS = settings(max_examples=25, deadline=None)


def _columns(x: torch.Tensor | np.ndarray, layout: ActionLayout) -> list[tuple]:
    return [(x[..., a.rot_col1], x[..., a.rot_col2]) for a in layout.arms]


def _rotation_channels(layout: ActionLayout) -> list[int]:
    return sorted(c for a in layout.arms for s in (a.rot_col1, a.rot_col2) for c in range(s.start, s.stop))


# ------------------------------------------------------------------ the projection itself
@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), layout=st.sampled_from([ActionLayout.bimanual(), ActionLayout.bimanual(6),
                                                               ActionLayout.real()]))
def test_gram_schmidt_projection_of_noisy_columns(seed: int, layout: ActionLayout) -> None:
    """P(x) for a noisy state x (every channel N(0, 1)): per arm b¹ = a¹/‖a¹‖ and b² the unit
    part of a² orthogonal to a¹ (the paper's column convention: the first *column* keeps its
    direction), P∘P = P, positions / grippers / points untouched, and P commutes with every
    frame change (P(ᵐ𝐓 x) = ᵐ𝐓 P(x), so "project before the frame change" equals "after")."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(3, 8, layout.dim))
    p = fr.project_rotation_columns(x, layout, "gram_schmidt")
    for (a1, a2), (b1, b2) in zip(_columns(x, layout), _columns(p, layout)):
        np.testing.assert_allclose(b1, a1 / np.linalg.norm(a1, axis=-1, keepdims=True), atol=1e-12)
        u2 = a2 - (b1 * a2).sum(-1, keepdims=True) * b1
        np.testing.assert_allclose(b2, u2 / np.linalg.norm(u2, axis=-1, keepdims=True), atol=1e-12)
        np.testing.assert_allclose((b1 * b2).sum(-1), 0.0, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(b2, axis=-1), 1.0, atol=1e-12)
    rot = _rotation_channels(layout)
    keep = [i for i in range(layout.dim) if i not in rot]
    np.testing.assert_array_equal(p[..., keep], x[..., keep])
    assert np.abs(p[..., rot] - x[..., rot]).max() > 0.1  # noisy columns are moved
    np.testing.assert_allclose(fr.project_rotation_columns(p, layout, "gram_schmidt"), p, atol=1e-12)
    T = random_poses(rng, 3 * layout.n_transforms, spread=1.0).reshape(3, 1, layout.n_transforms, 4, 4)
    np.testing.assert_allclose(fr.project_rotation_columns(fr.transform_noise(x, T, layout), layout, "gram_schmidt"),
                               fr.transform_noise(p, T, layout), atol=1e-12)
    # it is not the SVD projection (the nearest orthonormal pair moves the first column too)
    assert np.abs(fr.project_rotation_columns(x, layout, "svd") - p).max() > 1e-3


# ------------------------------------------------------------------ in the policy
def _ready(config: PolicyConfig) -> MoFPolicy:
    torch.manual_seed(0)
    policy = build_policy(config)
    policy.set_normalizer(fit_normalizer(config))
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():  # a router far from uniform: every expert's term counts in the fusion
        for p in policy.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.3)
    return policy


def _perfect_expert_terms(
    config: PolicyConfig, monkeypatch: pytest.MonkeyPatch
) -> tuple[MoFPolicy, DenoisingTerms, dict[str, torch.Tensor]]:
    """The training terms of `config` when every expert predicts exactly ᵐ𝐓_c ε_c, the noise in
    its own frame (the oracle of test_policy_mof's zero-loss test), and the losses. A first
    noising with the same generator gives ε_c; the second, identical one runs the oracle."""
    policy = _ready(config)
    batch = make_batch(config, 4, seed=2)
    seen: dict[str, ExpertFramePlan] = {}
    expert_inputs = policy._expert_inputs

    def capture_plan(x_k: torch.Tensor, plan: ExpertFramePlan) -> torch.Tensor:
        seen["plan"] = plan
        return expert_inputs(x_k, plan)

    monkeypatch.setattr(policy, "_expert_inputs", capture_plan)
    with torch.no_grad():
        gen = torch.Generator().manual_seed(0)
        eps = policy.denoising_terms(batch, generator=gen).eps
        monkeypatch.setattr(policy, "expert_predictions",
                            lambda inputs, k, cond, execution: seen["plan"].noises_to_experts(eps))
        terms = policy.denoising_terms(batch, generator=torch.Generator().manual_seed(0))
        losses = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    assert torch.equal(terms.eps, eps)  # the same noising both times: the oracle is exact
    return policy, terms, losses


@pytest.mark.parametrize("projection", ORTHO_PROJECTIONS)
def test_a_perfect_non_canonical_expert_maps_back_exactly_only_without_the_authors_projection(
    projection: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every expert predicts the training noise in its own frame. Without the projection (and
    with the state-only SVD one) each maps back to ε_c exactly, so L_mix = L_aux = 0. With the
    authors' Gram-Schmidt of every moved expert's prediction, the non-canonical experts' rotation
    columns come back as orthonormal pairs instead of ε_c's Gaussian ones (positions and grippers
    still exact) while the canonical expert stays exact: L_mix > 0, and L_aux, compared in each
    expert's own frame, stays 0."""
    config = preset("tiny", ortho_projection=projection)
    policy, t, losses = _perfect_expert_terms(config, monkeypatch)
    layout = policy.layout
    rot = _rotation_channels(layout)
    keep = [i for i in range(layout.dim) if i not in rot]
    assert policy.frames[0] == policy.canonical == "base_rel"
    assert (t.expert_noise_canonical[0] - t.eps).abs().max() < 1e-5  # the canonical expert: exact
    moved = t.expert_noise_canonical[1:]
    assert (moved[..., keep] - t.eps[..., keep]).abs().max() < 1e-5
    assert float(losses["loss_aux"]) < 1e-9
    if projection == "gram_schmidt":
        assert (moved[..., rot] - t.eps[..., rot]).abs().min(dim=-1).values.mean() > 0  # every entry moved
        assert (moved[..., rot] - t.eps[..., rot]).abs().max() > 0.5
        for c1, c2 in _columns(moved, layout):  # ᶜ𝐓_m is a rotation: the pair stays orthonormal
            assert (torch.linalg.vector_norm(c1, dim=-1) - 1).abs().max() < 1e-5
            assert (torch.linalg.vector_norm(c2, dim=-1) - 1).abs().max() < 1e-5
            assert (c1 * c2).sum(-1).abs().max() < 1e-5
        assert float(losses["loss_mix"]) > 0.05
    else:
        assert (moved - t.eps).abs().max() < 1e-5
        assert float(losses["loss_mix"]) < 1e-9


@pytest.mark.parametrize("projection", ["gram_schmidt", "svd_state"])
def test_moved_experts_see_orthonormal_columns_and_the_canonical_one_the_raw_state(projection: str) -> None:
    """At inference every non-canonical expert's input has orthonormal rotation columns (Gram-
    Schmidt of the state: b¹ ∥ the state's c¹ after the frame change; SVD: some orthonormal pair),
    the canonical expert's input is the noisy state itself, far from orthonormal at the first step."""
    cfg = preset("tiny", ortho_projection=projection, batched_experts=False)
    policy = _ready(cfg)
    seen: dict[int, list[torch.Tensor]] = {i: [] for i in range(4)}
    hooks = [d.register_forward_pre_hook(lambda m, args, i=i: seen[i].append(args[0].detach().clone()))
             for i, d in enumerate(policy.denoisers)]
    try:
        policy.predict_action(obs_of(make_batch(cfg, 1)))
    finally:
        for h in hooks:
            h.remove()

    def orth_error(x: torch.Tensor) -> float:
        errs = []
        for c1, c2 in _columns(x, policy.layout):
            c = torch.cat([c1, c2], dim=-1)
            R = col6_to_matrix(c)
            errs.append(float((torch.cat([R[..., 0], R[..., 1]], dim=-1) - c).abs().max()))
        return max(errs)

    assert all(orth_error(x) < 1e-4 for i in (1, 2, 3) for x in seen[i])
    assert orth_error(seen[0][0]) > 0.1


def test_the_ortho_proj_variant_is_the_authors_projection_and_booleans_read_as_before(tmp_path: Path) -> None:
    base = preset("tiny")
    assert base.ortho_projection == "none"
    assert with_variant(base, "ortho_proj").ortho_projection == "gram_schmidt"
    # configs written while the field was a boolean: True was the SVD state projection
    assert PolicyConfig.from_dict({"ortho_projection": True}).ortho_projection == "svd_state"
    assert PolicyConfig.from_dict({"ortho_projection": False}).ortho_projection == "none"
    for bad in ("gram-schmidt", "svd", 1, None):
        with pytest.raises(ValueError, match="ortho_projection must be one of"):
            PolicyConfig(ortho_projection=bad)  # type: ignore[arg-type]
    # an old checkpoint (its config.json stores the boolean, hashed as written) loads as svd_state
    cfg = base.replace(ortho_projection="svd_state")
    policy = _ready(cfg)
    assert isinstance(policy.normalizer, FrameNormalizer)
    path = save_checkpoint(tmp_path / "ckpt", policy, RunConfig(policy=cfg.to_dict()), policy.normalizer, None, TrainState())
    stored = json.loads((path / CONFIG_FILE).read_text())
    stored["run"]["policy"]["ortho_projection"] = True
    stored["config_sha256"] = config_sha256(stored)
    (path / CONFIG_FILE).write_text(json.dumps(stored))
    loaded = load_checkpoint(path)
    assert loaded.policy.config.ortho_projection == "svd_state"
    obs = obs_of(make_batch(cfg, 1))
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(0)).actions
    b = loaded.policy.predict_action(obs, generator=torch.Generator().manual_seed(0)).actions
    assert torch.equal(a, b)
