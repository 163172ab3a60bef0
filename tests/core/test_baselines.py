"""Baselines and ablations: single-frame DP, MoE-DP, the same-frame ensemble, variant switches."""

from __future__ import annotations

import pytest
import torch

from mof_core.frames import FRAME_NAMES
from mof_core.policy import build_policy, preset
from mof_core.policy.baselines import MoEDPPolicy
from mof_core.policy.config import VARIANTS, with_variant
from mof_core.policy.mof import MoFPolicy
from tests.core.policy_helpers import fit_normalizer, make_batch, obs_of

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def ready(cfg, seed: int = 0):  # type: ignore[no-untyped-def]
    torch.manual_seed(seed)
    policy = build_policy(cfg)
    policy.set_normalizer(fit_normalizer(cfg))
    return policy


@pytest.mark.parametrize("frame", FRAME_NAMES)
def test_single_frame_dp_in_every_frame(frame: str) -> None:
    cfg = preset("tiny", f"dp_{frame}")
    assert cfg.experts == (frame,) and cfg.canonical == frame and cfg.weighting == "single" and cfg.lambda_aux == 0
    policy = ready(cfg)
    assert isinstance(policy, MoFPolicy) and len(policy.denoisers) == 1 and policy.router is None
    batch = make_batch(cfg, 2)
    with torch.no_grad():
        losses = policy.compute_loss(batch)
    assert torch.equal(losses["loss"], losses["loss_mix"]) and float(losses["loss_aux"]) == 0.0
    out = policy.predict_action(obs_of(batch))
    assert out.mode == "single" and out.expert_names == (frame,)
    assert torch.equal(out.router_weights, torch.ones(2, cfg.scheduler.num_inference_steps, 1))


def test_same_frame_ensemble_of_identical_denoisers_is_the_single_dp() -> None:
    # 4 copies of one denoiser, one frame, uniform weights: the mean of 4 equal predictions is the
    # prediction, so the chunk must equal single-frame DP with that denoiser, step by step.
    ens_cfg = preset("tiny", "same_frame_ensemble")
    assert ens_cfg.experts == ("base_rel",) * 4 and ens_cfg.weighting == "uniform"
    ens = ready(ens_cfg)
    dp = ready(preset("tiny", "dp_base_rel"))
    with torch.no_grad():
        for p in dp.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    state = dp.denoisers[0].state_dict()
    for d in ens.denoisers:
        d.load_state_dict(state)
    batch = make_batch(ens_cfg, 3)
    for execution in ("loop", "batched"):
        a = ens.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(1), execution=execution)
        b = dp.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(1))
        assert (a.actions - b.actions).abs().max() < 1e-4
        assert a.expert_names == ("base_rel#0", "base_rel#1", "base_rel#2", "base_rel#3")
    # and its loss: L_mix is DP's loss, L_aux is 4 times it (each expert sees the same target)
    with torch.no_grad():
        la = ens.compute_loss(batch, generator=torch.Generator().manual_seed(2))
        lb = dp.compute_loss(batch, generator=torch.Generator().manual_seed(2))
    assert abs(float(la["loss_mix"]) - float(lb["loss_mix"])) < 1e-4
    assert abs(float(la["loss_aux"]) - 4 * float(lb["loss_mix"])) < 1e-3


def test_moe_dp_mixes_the_conditioning_and_denoises_in_one_frame() -> None:
    cfg = preset("tiny", "moe_dp")
    assert cfg.method == "moe_dp" and cfg.experts == ("base_rel",)
    policy = ready(cfg)
    assert isinstance(policy, MoEDPPolicy) and len(policy.denoisers) == 1
    with torch.no_grad():
        policy.cond_moe.gate.weight.normal_()
    batch = make_batch(cfg, 4)
    out = policy.predict_action(obs_of(batch))
    assert out.expert_names == tuple(f"moe_{j}" for j in range(cfg.moe_experts)) and out.mode == "router"
    w = out.router_weights
    assert w.shape == (4, cfg.scheduler.num_inference_steps, cfg.moe_experts)
    assert torch.allclose(w.sum(-1), torch.ones(4, cfg.scheduler.num_inference_steps), atol=1e-6)
    assert torch.equal(w[:, :1].expand_as(w), w)  # the gate acts on the conditioning: one value per chunk
    assert (w[0, 0] - w[1, 0]).abs().max() > 1e-4  # and depends on the observation
    losses = policy.compute_loss(batch)
    losses["loss"].backward()
    assert policy.cond_moe.gate.weight.grad is not None and policy.cond_moe.gate.weight.grad.abs().sum() > 0
    assert all(e[0].weight.grad.abs().sum() > 0 for e in policy.cond_moe.experts)


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_builds_trains_and_samples(variant: str) -> None:
    # Five Adam steps on one batch with the noise and timesteps held fixed (the same generator
    # seed each time): the objective is then a fixed function of the weights, so it must go down,
    # every parameter must have been reached by the gradient (a module cut off from the loss,
    # e.g. a router whose weights are detached, stays bit-identical), and the samples must move.
    cfg = preset("tiny", variant)
    policy = ready(cfg)
    batch = make_batch(cfg, 4)

    def losses() -> dict[str, torch.Tensor]:
        return policy.compute_loss(batch, generator=torch.Generator().manual_seed(3))

    def sample() -> torch.Tensor:
        return policy.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(4)).actions

    with torch.no_grad():
        first = losses()
    assert all(bool(torch.isfinite(v)) for v in first.values())
    assert (float(first["loss_aux"]) == 0.0) == (cfg.lambda_aux == 0.0)
    before_actions = sample()
    assert before_actions.shape == (4, cfg.horizon, 20) and bool(torch.isfinite(before_actions).all())
    params = dict(policy.named_parameters())
    before = {name: p.detach().clone() for name, p in params.items()}
    optimizer = torch.optim.Adam(params.values(), lr=1e-3)
    policy.train()
    for _ in range(5):
        optimizer.zero_grad()
        losses()["loss"].backward()
        optimizer.step()
    with torch.no_grad():
        last = losses()
    assert float(last["loss"]) < 0.99 * float(first["loss"])
    untrained = [name for name, p in params.items() if torch.equal(p.detach(), before[name])]
    assert untrained == []
    after_actions = sample()
    assert bool(torch.isfinite(after_actions).all()) and (after_actions - before_actions).abs().max() > 1e-4


def test_ablation_switches_change_what_they_name() -> None:
    base = preset("tiny")
    assert with_variant(base, "without_left").experts == ("base_rel", "right", "rel_traj")
    assert with_variant(base, "canonical_rel_traj").canonical == "rel_traj"
    assert with_variant(base, "no_aux").lambda_aux == 0.0 and base.lambda_aux == 1.0
    aux_mean = with_variant(base, "aux_mean")
    assert aux_mean.aux_reduction == "mean" and base.aux_reduction == "sum" and aux_mean.lambda_aux == base.lambda_aux
    assert with_variant(base, "ortho_proj").ortho_projection == "gram_schmidt" and base.ortho_projection == "none"
    assert with_variant(base, "mof_ensemble").weighting == "uniform"
    # canonical outside the expert set is allowed (the scheduler frame is a free choice)
    cfg = with_variant(with_variant(base, "without_base_rel"), "mof_moe")
    assert cfg.canonical == "base_rel" and "base_rel" not in cfg.experts
    policy = ready(cfg)
    assert policy.predict_action(obs_of(make_batch(cfg, 1))).router_weights.shape[-1] == 3
    with pytest.raises(ValueError, match="not an expert"):
        with_variant(cfg, "without_base_rel")
