"""Per-expert noise errors: the uniform-ensemble bound, and the evaluation on a real MoF policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mof_core.analysis.expert_errors import evaluate_expert_errors, fused_error_bound


@pytest.mark.parametrize("n_experts,lam", [(4, 1.0), (4, 0.1), (3, 2.0), (2, 1.0)])
def test_bound_is_the_stationary_point_of_the_mixed_plus_auxiliary_loss(n_experts: int, lam: float) -> None:
    """Minimize ‖mean(u) − ε‖² + λ Σ‖u_m − ε‖² over the free experts with expert 0 stuck at
    ε + δ_b (gradient descent on real tensors): the fused error is fused_error_bound · δ_b."""
    torch.manual_seed(0)
    eps = torch.randn(64, 8)
    delta_b = torch.randn(64, 8)
    free = torch.zeros(n_experts - 1, 64, 8, requires_grad=True)
    opt = torch.optim.LBFGS([free], max_iter=200, tolerance_grad=1e-12, tolerance_change=1e-14)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        u = torch.cat([(eps + delta_b)[None], eps[None] + free])
        loss = ((u.mean(0) - eps) ** 2).sum() + lam * ((u - eps) ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    fused = torch.cat([(eps + delta_b)[None], eps[None] + free]).mean(0) - eps
    torch.testing.assert_close(fused, fused_error_bound(n_experts, lam) * delta_b, atol=1e-5, rtol=1e-4)


def test_bound_limits() -> None:
    assert fused_error_bound(4, 1.0) == pytest.approx(4 / 19)
    assert fused_error_bound(1, 1.0) == 1.0  # one expert: its error is the fused one
    assert fused_error_bound(4, 0.0) == 0.0  # no auxiliary loss: the others cancel it entirely
    with pytest.raises(ValueError):
        fused_error_bound(0, 1.0)


def test_expert_errors_of_an_ensemble(tmp_path: Path) -> None:
    from mof_core.data.store import EpisodeStore
    from mof_core.data.synthetic import Fig1DatasetConfig, make_fig1_store
    from mof_core.experiments.fig1 import Fig1Settings, run_config_for
    from mof_core.train.setup import prepare_training

    make_fig1_store(tmp_path / "s.zarr", Fig1DatasetConfig(n_episodes=6, episode_length=12), progress=False)
    store = EpisodeStore.open(tmp_path / "s.zarr")
    settings = Fig1Settings(steps=1, n_episodes=6, val_episodes=2, episode_length=12)
    setup = prepare_training(run_config_for(settings, "mof_ensemble+canonical_left"), store, progress=False)
    policy, sampler = setup.policy, setup.val_sampler
    assert sampler is not None
    res = evaluate_expert_errors(policy, sampler, seed=3, repeats=2, batch_size=7)
    assert res.expert_names == ("base_rel", "left", "right", "rel_traj")
    assert res.n_samples == 2 * len(sampler)
    assert all(w == pytest.approx(0.25) for w in res.mean_weights.values())
    # the fused prediction is the mean of the experts' (Minkowski: its RMS is at most their mean)
    assert res.fused_rms <= np.mean(list(res.expert_rms.values())) + 1e-9
    assert res.to_dict() == evaluate_expert_errors(policy, sampler, seed=3, repeats=2, batch_size=7).to_dict()
    assert res.fused_rms != evaluate_expert_errors(policy, sampler, seed=4, repeats=2, batch_size=7).fused_rms
    # under the canonical scale the noise map is orthogonal: an expert's error in the canonical
    # frame is its error against its own auxiliary target
    batch = {k: torch.from_numpy(np.ascontiguousarray(v)).float()
             for k, v in sampler.batch(np.arange(len(sampler))).items() if k in (*policy.config.obs_keys, "action")}
    policy.eval()
    with torch.no_grad():
        t = policy.denoising_terms(batch, torch.Generator().manual_seed(0))
    own = ((t.expert_noise - t.expert_targets()) ** 2).mean(dim=(1, 2, 3))
    canonical = ((t.expert_noise_canonical - t.eps[None]) ** 2).mean(dim=(1, 2, 3))
    torch.testing.assert_close(own, canonical, rtol=1e-4, atol=1e-6)
