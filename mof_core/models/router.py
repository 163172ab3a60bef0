"""The MoF-MoE router (App. C.3): expert weights from the conditioning and the diffusion step.

    w(c, k) = softmax(MLP([c, e_k])) ∈ Δ^{E−1},   e_k = MLP(sinusoid(k)),

an MLP with hidden width 512 (paper), Mish activations, over the diffuser-conditioning
embedding c (visual features and canonical-frame proprioception) and the router's own step
embedding e_k. The last layer starts at zero so an untrained router is exactly uniform
(w = 1/E): training starts from MoF-Ensemble and learns to depart from it.

`uniform_weights` is MoF-Ensemble's fixed w_m = 1/|F|.
"""

from __future__ import annotations

import torch
from torch import nn

from mof_core.models.unet1d import SinusoidalPosEmb


class FrameRouter(nn.Module):
    """(c (B, G), k (B,) or scalar) → w (B, E), rows on the simplex."""

    def __init__(self, cond_dim: int, n_experts: int, hidden_dim: int = 512, n_hidden: int = 2, step_embed_dim: int = 128) -> None:
        super().__init__()
        if n_experts < 1 or cond_dim < 0 or hidden_dim < 1 or n_hidden < 1:
            raise ValueError(f"FrameRouter: bad sizes cond_dim={cond_dim}, n_experts={n_experts}, hidden={hidden_dim}, n_hidden={n_hidden}")
        self.n_experts = n_experts
        self.cond_dim = cond_dim
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim), nn.Linear(step_embed_dim, step_embed_dim), nn.Mish()
        )
        layers: list[nn.Module] = []
        width = cond_dim + step_embed_dim
        for _ in range(n_hidden):
            layers += [nn.Linear(width, hidden_dim), nn.Mish()]
            width = hidden_dim
        self.mlp = nn.Sequential(*layers)
        self.head = nn.Linear(width, n_experts)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def logits(self, cond: torch.Tensor, timestep: torch.Tensor | int) -> torch.Tensor:
        if cond.ndim != 2 or cond.shape[1] != self.cond_dim:
            raise ValueError(f"router conditioning must be (B, {self.cond_dim}), got {tuple(cond.shape)}")
        k = torch.as_tensor(timestep, device=cond.device)
        if k.ndim == 0:
            k = k.expand(cond.shape[0])
        e = self.step_encoder(k)
        return self.head(self.mlp(torch.cat([cond, e], dim=-1)))

    def forward(self, cond: torch.Tensor, timestep: torch.Tensor | int) -> torch.Tensor:
        return torch.softmax(self.logits(cond, timestep), dim=-1)


def uniform_weights(batch: int, n_experts: int, like: torch.Tensor) -> torch.Tensor:
    """(B, E) of 1/E (MoF-Ensemble)."""
    return torch.full((batch, n_experts), 1.0 / n_experts, dtype=like.dtype, device=like.device)
