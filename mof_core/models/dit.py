"""DiT denoiser (Peebles & Xie) over the action chunk, for the real-robot config (App. D.2).

Tokens are the horizon's action steps: h⁰_τ = W_in x_τ + P_τ (learned positions). The
conditioning vector c = e_k + W_c o (step embedding plus the projected observation embedding)
modulates every block through adaLN-Zero:

    (β₁, γ₁, α₁, β₂, γ₂, α₂) = Linear(SiLU(c)),
    h ← h + α₁ ⊙ Attn(LN(h) ⊙ (1 + γ₁) + β₁),
    h ← h + α₂ ⊙ MLP(LN(h) ⊙ (1 + γ₂) + β₂),

with the modulation layers and the output layer initialised at zero (each block starts as the
identity, the network as ε̂ = 0). Output ε̂_τ = W_out(LN(h_τ) ⊙ (1 + γ) + β). Attention is
written with plain matmuls; the batched experts (`mof_core.models.batched.StackedDiT`) mirror it.
"""

from __future__ import annotations

import math
from typing import cast

import torch
from torch import nn

from mof_core.models.unet1d import SinusoidalPosEmb


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class DiTBlock(nn.Module):
    def __init__(self, d_model: int, n_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model {d_model} is not divisible by n_heads {n_heads}")
        self.n_heads = n_heads
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.attn_out = nn.Linear(d_model, d_model)
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        hidden = int(d_model * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(d_model, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, d_model))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 6 * d_model))
        nn.init.zeros_(cast(nn.Linear, self.adaLN_modulation[1]).weight)
        nn.init.zeros_(cast(nn.Linear, self.adaLN_modulation[1]).bias)

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        h = self.n_heads
        q, k, v = self.qkv(x).view(b, t, 3, h, d // h).permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // h), dim=-1)
        return self.attn_out((att @ v).transpose(1, 2).reshape(b, t, d))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        s1, g1, a1, s2, g2, a2 = self.adaLN_modulation(c).chunk(6, dim=-1)
        x = x + a1[:, None] * self.attention(_modulate(self.norm1(x), s1, g1))
        return x + a2[:, None] * self.mlp(_modulate(self.norm2(x), s2, g2))


class DiTDenoiser(nn.Module):
    """ε_θ(x, k, o): (B, T, D), (B,) or scalar, (B, G) → (B, T, D). Same call as ConditionalUnet1D."""

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        horizon: int,
        d_model: int = 256,
        n_layers: int = 8,
        n_heads: int = 4,
        mlp_ratio: float = 4.0,
        step_embed_dim: int = 128,
    ) -> None:
        super().__init__()
        if input_dim < 1 or global_cond_dim < 0 or horizon < 1 or n_layers < 1:
            raise ValueError(f"DiTDenoiser: bad sizes input_dim={input_dim}, global_cond_dim={global_cond_dim}, horizon={horizon}, n_layers={n_layers}")
        self.input_dim = input_dim
        self.global_cond_dim = global_cond_dim
        self.horizon = horizon
        self.input_proj = nn.Linear(input_dim, d_model)
        self.pos_emb = nn.Parameter(torch.randn(1, horizon, d_model) * 0.02)
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim), nn.Linear(step_embed_dim, d_model), nn.SiLU(), nn.Linear(d_model, d_model)
        )
        self.cond_proj = nn.Linear(global_cond_dim, d_model) if global_cond_dim else None
        self.blocks = nn.ModuleList([DiTBlock(d_model, n_heads, mlp_ratio) for _ in range(n_layers)])
        self.final_norm = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 2 * d_model))
        self.output_proj = nn.Linear(d_model, input_dim)
        for lin in (cast(nn.Linear, self.final_modulation[1]), self.output_proj):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor | None = None) -> torch.Tensor:
        if sample.ndim != 3 or sample.shape[1:] != (self.horizon, self.input_dim):
            raise ValueError(f"sample must be (B, {self.horizon}, {self.input_dim}), got {tuple(sample.shape)}")
        b = sample.shape[0]
        k = torch.as_tensor(timestep, device=sample.device)
        if k.ndim == 0:
            k = k.expand(b)
        c = self.step_encoder(k)
        if self.cond_proj is not None:
            if global_cond is None or global_cond.shape != (b, self.global_cond_dim):
                raise ValueError(f"global_cond must be ({b}, {self.global_cond_dim}), got {None if global_cond is None else tuple(global_cond.shape)}")
            c = c + self.cond_proj(global_cond)
        x = self.input_proj(sample) + self.pos_emb
        for blk in self.blocks:
            x = blk(x, c)
        shift, scale = self.final_modulation(c).chunk(2, dim=-1)
        return self.output_proj(_modulate(self.final_norm(x), shift, scale))

