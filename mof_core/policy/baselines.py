"""Baselines of the paper's comparison (Sec. 4, App. B.4), built on `MoFPolicy`.

* Single-frame DP (in any frame, the base frame included) and the same-frame ensemble are
  `MoFPolicy` configurations (one expert / E experts in one frame with uniform weights); see
  `mof_core.policy.config.with_variant`.
* MoE-DP (`MoEDPPolicy`) puts the mixture in the *conditioning pathway* (App. B.4, Fig. 6a):
  K conditioning experts h_j (MLPs) and a softmax gate over the observation embedding o,

      c̃ = Σ_j g_j(o) h_j(o),    g(o) = softmax(W_g o + b_g),

  feed one denoiser in one action frame. Its reported "router weights" are the gate g (the same
  at every denoising step, mode ``router``, names ``moe_0`` … ``moe_{K−1}``).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from mof_core.policy.config import PolicyConfig
from mof_core.policy.mof import MoFPolicy


class ConditioningMoE(nn.Module):
    """(B, G) → ((B, G) mixed conditioning, (B, K) gate)."""

    def __init__(self, dim: int, n_experts: int, hidden: int) -> None:
        super().__init__()
        self.experts = nn.ModuleList(
            [nn.Sequential(nn.Linear(dim, hidden), nn.Mish(), nn.Linear(hidden, dim)) for _ in range(n_experts)]
        )
        self.gate = nn.Linear(dim, n_experts)

    def forward(self, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        g = torch.softmax(self.gate(cond), dim=-1)
        h = torch.stack([e(cond) for e in self.experts], dim=1)  # (B, K, G)
        return (g[..., None] * h).sum(dim=1), g


class MoEDPPolicy(MoFPolicy):
    """Diffusion Policy in one frame with a mixture of experts in the conditioning pathway."""

    def __init__(self, config: PolicyConfig, expert_device: torch.device | str | None = None) -> None:
        if config.method != "moe_dp":
            raise ValueError(f"MoEDPPolicy needs method 'moe_dp', got {config.method!r}")
        super().__init__(config, expert_device)
        self.cond_moe = ConditioningMoE(self.obs_encoder.cond_dim, config.moe_experts, config.moe_hidden)

    @property
    def reported_names(self) -> tuple[str, ...]:
        return tuple(f"moe_{j}" for j in range(self.config.moe_experts))

    def conditioning(
        self, obs: Mapping[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        cond = self.obs_encoder.conditioning(obs, self.frames, generator)  # (1, B, G)
        mixed, gate = self.cond_moe(cond[0])
        return mixed[None], None, gate

    def _weights(self, router_cond: torch.Tensor | None, k: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        # one denoiser: its prediction is the fused one
        return torch.ones(like.shape[0], 1, dtype=like.dtype, device=like.device)
