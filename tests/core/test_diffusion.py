"""DDIM wrapper and the fused sampling loop: forward process, exact recovery with an oracle."""

from __future__ import annotations

import pytest
import torch

from mof_core.diffusion import fused_sample, inference_timesteps, make_scheduler, sample_training_noise
from mof_core.policy.config import SchedulerConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_scheduler_settings_of_the_paper() -> None:
    sim = make_scheduler(SchedulerConfig())  # App. C.3: 50 training / 16 inference steps
    assert sim.config.num_train_timesteps == 50
    ts = inference_timesteps(sim, 16)
    assert len(ts) == 16 and bool((ts[:-1] > ts[1:]).all()) and int(ts[-1]) == 0
    real = make_scheduler(SchedulerConfig(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2"))
    assert real.config.beta_schedule == "squaredcos_cap_v2" and real.config.prediction_type == "epsilon"
    # squared-cosine: ᾱ_t = cos²((t/T + s)/(1 + s) · π/2) / cos²(s/(1+s) · π/2), s = 0.008 (clipped betas)
    a = real.alphas_cumprod
    assert a[0] > 0.999 and a[-1] < 1e-3 and bool((a[1:] < a[:-1]).all())
    with pytest.raises(ValueError, match="epsilon"):
        SchedulerConfig(prediction_type="sample")
    with pytest.raises(ValueError, match="exceeds"):
        SchedulerConfig(num_train_timesteps=10, num_inference_steps=16)


def test_forward_process_is_the_closed_form() -> None:
    sched = make_scheduler(SchedulerConfig())
    x0 = torch.randn(6, 8, 20)
    g = torch.Generator().manual_seed(0)
    xk, eps, k = sample_training_noise(sched, x0, g)
    a = sched.alphas_cumprod[k].view(-1, 1, 1)
    assert torch.allclose(xk, a.sqrt() * x0 + (1 - a).sqrt() * eps, atol=1e-6)
    assert int(k.min()) >= 0 and int(k.max()) < 50
    g2 = torch.Generator().manual_seed(0)
    xk2, _, _ = sample_training_noise(sched, x0, g2)
    assert torch.equal(xk, xk2)


def test_ddim_with_an_oracle_predictor_recovers_the_clean_sample() -> None:
    # ε̂ = (x_k − √ᾱ_k x0)/√(1−ᾱ_k) is the exact noise for a known x0: deterministic DDIM must
    # land on x0 whatever the start, and the loop must record each step's weights.
    cfg = SchedulerConfig(clip_sample=False)
    sched = make_scheduler(cfg)
    x0 = torch.rand(2, 8, 20) - 0.5
    a = sched.alphas_cumprod
    seen = []

    def oracle(x: torch.Tensor, i: int, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ak = a[int(k)]
        seen.append(int(k))
        w = torch.tensor([[0.2, 0.8], [0.5, 0.5]]) + i
        return (x - ak.sqrt() * x0) / (1 - ak).sqrt(), w / w.sum(-1, keepdim=True)

    out = fused_sample(sched, oracle, (2, 8, 20), 16, generator=torch.Generator().manual_seed(1))
    assert (out.x0 - x0).abs().max() < 1e-4
    assert out.weights.shape == (2, 16, 2)
    assert seen == [int(t) for t in sched.timesteps]
    assert torch.allclose(out.weights.sum(-1), torch.ones(2, 16))


def test_a_wrong_prediction_shape_is_refused() -> None:
    sched = make_scheduler(SchedulerConfig())

    def bad(x: torch.Tensor, i: int, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return x[:, :-1], torch.ones(x.shape[0], 1)

    with pytest.raises(ValueError, match="fused prediction"):
        fused_sample(sched, bad, (1, 8, 20), 4)
