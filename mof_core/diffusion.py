"""DDIM scheduler (diffusers) and MoF's fused sampling loop (Sec. 3.2, eq. 1).

Training uses the forward process of the scheduler,

    x_k = √ᾱ_k x_0 + √(1 − ᾱ_k) ε,   ε ~ N(0, I),  k ~ U{0, …, K−1},

and sampling runs DDIM (η = 0) over the inference steps k_S > … > k_1, replacing the single noise
prediction by the fused canonical-frame prediction

    ε̂_c(x_k, k) = Σ_m w_m(k) · ᶜ𝐓_m( ε_m( ᵐ𝒯_c(x_k), o; k ) ),

so the scheduler is untouched and every expert follows the same trajectory (`fused_sample`).
The per-step predictor is a callable returning the fused ε̂ and the weights w (B, E) used, so
the loop records the router weights of every step of every sample.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import torch

if TYPE_CHECKING:
    # diffusers' __init__ declares DDIMScheduler first as its torch-less placeholder
    # (utils.dummy_pt_objects, no scheduler methods); type against the real class.
    from diffusers.schedulers.scheduling_ddim import DDIMScheduler, DDIMSchedulerOutput
else:
    from diffusers import DDIMScheduler

from mof_core.diffusion_config import SchedulerConfig

#: (x_k (B, H, D), step index i, timestep k) → (ε̂ (B, H, D), w (B, E))
FusedPredictor = Callable[[torch.Tensor, int, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def make_scheduler(config: SchedulerConfig) -> DDIMScheduler:
    """diffusers' DDIMScheduler with Diffusion Policy's settings (set_alpha_to_one, offset 0)."""
    return DDIMScheduler(
        num_train_timesteps=config.num_train_timesteps,
        beta_start=0.0001,
        beta_end=0.02,
        beta_schedule=config.beta_schedule,
        clip_sample=config.clip_sample,
        set_alpha_to_one=True,
        steps_offset=0,
        prediction_type=config.prediction_type,
    )


def sample_training_noise(
    scheduler: DDIMScheduler, x0: torch.Tensor, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(x_k, ε, k) for clean x0 (B, H, D): ε ~ N(0, I), k ~ U{0..K−1} per sample."""
    b = x0.shape[0]
    eps = torch.randn(x0.shape, generator=generator, dtype=x0.dtype, device="cpu").to(x0.device)
    # diffusers types config as dict[str, Any]; the FrozenDict it is also has attribute access
    k = torch.randint(0, scheduler.config.num_train_timesteps, (b,), generator=generator, device="cpu").to(x0.device)  # type: ignore[attr-defined]
    return scheduler.add_noise(x0, eps, k), eps, k  # type: ignore[arg-type]  # diffusers annotates timesteps as the legacy torch.IntTensor


def inference_timesteps(scheduler: DDIMScheduler, num_inference_steps: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """The DDIM timesteps k_S > … > k_1 (sets the scheduler's state)."""
    scheduler.set_timesteps(num_inference_steps, device=device)
    return scheduler.timesteps


@dataclass
class SampleResult:
    x0: torch.Tensor  # (B, H, D) the denoised canonical-frame state
    weights: torch.Tensor  # (B, steps, E) the weights used at every step


def fused_sample(
    scheduler: DDIMScheduler,
    predictor: FusedPredictor,
    shape: tuple[int, int, int],
    num_inference_steps: int,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    timesteps: torch.Tensor | None = None,
) -> SampleResult:
    """DDIM from x_K ~ N(0, I) in the canonical frame with the fused prediction at every step.

    `timesteps` must be what `inference_timesteps` returned for this scheduler (pass it when the
    predictor precomputed something per step); otherwise the scheduler is set here.
    """
    if timesteps is None:
        timesteps = inference_timesteps(scheduler, num_inference_steps, device)
    x = torch.randn(shape, generator=generator, dtype=dtype, device="cpu").to(device)
    weights = []
    for i, k in enumerate(timesteps):
        eps, w = predictor(x, i, k)
        if eps.shape != x.shape:
            raise ValueError(f"fused prediction has shape {tuple(eps.shape)}, the state {tuple(x.shape)}")
        weights.append(w)
        x = cast("DDIMSchedulerOutput", scheduler.step(eps, k, x, eta=0.0, generator=generator)).prev_sample  # return_dict=True
    return SampleResult(x0=x, weights=torch.stack(weights, dim=1))
