"""Diffusion Policy's conditional 1D U-Net (Chi et al., `ConditionalUnet1D`), FiLM-conditioned.

The denoiser ε_θ(x_k, k, c) of one frame expert. Shapes: x (B, T, D) action chunk (T = horizon,
D = action dim), k (B,) integer diffusion steps, c (B, G) the global conditioning vector (the
observation embedding). Module and parameter names follow the Diffusion Policy code so that its
checkpoints map one-to-one (``diffusion_step_encoder``, ``down_modules``, ``mid_modules``,
``up_modules``, ``final_conv``).

Structure, for down dims [d₁, d₂, d₃] (paper: [256, 512, 1024]) and kernel size κ (paper: 5):

* step embedding  e_k = MLP(sinusoid(k)) ∈ ℝ^{E_k}  (E_k = 128), conditioning  z = [e_k, c];
* residual block  y = Conv(GN(Mish)) ∘ FiLM_z ∘ Conv(GN(Mish))(x) + Res(x),
  FiLM: h ↦ γ(z) ⊙ h + β(z) with [γ, β] = Linear(Mish(z)) per channel (``cond_predict_scale``);
* down path: two residual blocks per level, then a stride-2 convolution (not on the last level);
  mid: two blocks at d₃; up path: concatenate the skip, two blocks, transposed-conv ×2 upsample;
  final: Conv block then a 1×1 convolution back to D channels.

The horizon must be divisible by 4 (two down-samplings). The step-embedding and FiLM inputs are
exposed (`step_embedding`, `ConditionalResidualBlock1D.film`) so the batched executor in
`mof_core.models.batched` can precompute them once per chunk.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, cast

import torch
from torch import nn

if TYPE_CHECKING:
    #: one down/up level as the loops unpack it: ``nn.ModuleList([res1, res2, down- or upsample])``
    _Level = tuple["ConditionalResidualBlock1D", "ConditionalResidualBlock1D", nn.Module]


class SinusoidalPosEmb(nn.Module):
    """Transformer sinusoid of a scalar step: [sin(k ω_i), cos(k ω_i)], ω_i = 10000^{-i/(h-1)}."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"SinusoidalPosEmb dim must be an even number ≥ 4, got {dim}")
        self.dim = dim

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        scale = math.log(10000) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=k.device, dtype=torch.float32) * -scale)
        arg = k.to(torch.float32)[:, None] * freqs[None, :]
        return torch.cat((arg.sin(), arg.cos()), dim=-1)


class Downsample1d(nn.Module):
    """Stride-2 convolution, T ↦ T/2."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, 3, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class Upsample1d(nn.Module):
    """Transposed convolution (kernel 4, stride 2, padding 1), T ↦ 2T."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class Conv1dBlock(nn.Module):
    """Conv1d → GroupNorm → Mish (``block.0``, ``block.1``, ``block.2`` as in Diffusion Policy)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int = 8) -> None:
        super().__init__()
        if out_channels % n_groups:
            raise ValueError(f"Conv1dBlock: {out_channels} channels are not divisible into {n_groups} groups")
        self.block = nn.Sequential(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM between them and a (1×1) residual connection."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        cond_dim: int,
        kernel_size: int = 3,
        n_groups: int = 8,
        cond_predict_scale: bool = True,
    ) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            [
                Conv1dBlock(in_channels, out_channels, kernel_size, n_groups=n_groups),
                Conv1dBlock(out_channels, out_channels, kernel_size, n_groups=n_groups),
            ]
        )
        self.out_channels = out_channels
        self.cond_predict_scale = cond_predict_scale
        cond_channels = out_channels * 2 if cond_predict_scale else out_channels
        # index 1 holds the Linear, as in Diffusion Policy (0: Mish, 2: Rearrange there).
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, cond_channels))
        self.residual_conv: nn.Module = (
            nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def film(self, cond: torch.Tensor) -> torch.Tensor:
        """FiLM parameters (B, C·(2 if scale else 1)) from the conditioning vector z."""
        return self.cond_encoder(cond)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, film: torch.Tensor | None = None) -> torch.Tensor:
        out = self.blocks[0](x)
        embed = self.film(cond) if film is None else film
        if self.cond_predict_scale:
            scale, bias = embed[:, : self.out_channels, None], embed[:, self.out_channels :, None]
            out = scale * out + bias
        else:
            out = out + embed[:, :, None]
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    """ε_θ(x, k, c): (B, T, D), (B,), (B, G) → (B, T, D).

    Args:
        input_dim: action channels D.
        global_cond_dim: G, the observation-embedding width (0: unconditional).
        diffusion_step_embed_dim: E_k (paper 128).
        down_dims: channel widths per level (paper [256, 512, 1024]).
        kernel_size: κ (paper 5).
        n_groups: GroupNorm groups (paper 8).
        cond_predict_scale: FiLM with scale and bias (True, Diffusion Policy's image setting).
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 128,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        cond_predict_scale: bool = True,
    ) -> None:
        super().__init__()
        if input_dim < 1 or global_cond_dim < 0:
            raise ValueError(f"ConditionalUnet1D: bad dims input_dim={input_dim}, global_cond_dim={global_cond_dim}")
        if len(down_dims) < 2:
            raise ValueError(f"ConditionalUnet1D needs at least two levels, got down_dims={list(down_dims)}")
        if kernel_size % 2 != 1:
            raise ValueError(f"ConditionalUnet1D kernel_size must be odd (same padding), got {kernel_size}")
        self.input_dim = input_dim
        self.global_cond_dim = global_cond_dim
        self.down_dims = tuple(int(d) for d in down_dims)
        self.kernel_size = kernel_size
        self.n_groups = n_groups
        self.cond_predict_scale = cond_predict_scale
        dsed = diffusion_step_embed_dim
        self.diffusion_step_embed_dim = dsed
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed)
        )
        cond_dim = dsed + global_cond_dim
        all_dims = [input_dim, *self.down_dims]
        in_out = list(itertools.pairwise(all_dims))

        def block(i: int, o: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(i, o, cond_dim, kernel_size, n_groups, cond_predict_scale)

        mid = all_dims[-1]
        self.mid_modules = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.down_modules = nn.ModuleList()
        for ind, (dim_in, dim_out) in enumerate(in_out):
            is_last = ind >= len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList(
                    [block(dim_in, dim_out), block(dim_out, dim_out), Downsample1d(dim_out) if not is_last else nn.Identity()]
                )
            )
        self.up_modules = nn.ModuleList()
        for dim_in, dim_out in reversed(in_out[1:]):
            # Diffusion Policy upsamples after every up level (its is_last test never fires).
            self.up_modules.append(nn.ModuleList([block(dim_out * 2, dim_in), block(dim_in, dim_in), Upsample1d(dim_in)]))
        self.final_conv = nn.Sequential(
            Conv1dBlock(self.down_dims[0], self.down_dims[0], kernel_size, n_groups), nn.Conv1d(self.down_dims[0], input_dim, 1)
        )

    @property
    def horizon_multiple(self) -> int:
        """The horizon must be a multiple of this (one factor 2 per down-sampling)."""
        return 2 ** (len(self.down_dims) - 1)

    def residual_blocks(self) -> list[ConditionalResidualBlock1D]:
        """All FiLM blocks in execution order (down, mid, up)."""
        blocks: list[ConditionalResidualBlock1D] = []
        for res1, res2, _ in cast("Iterable[_Level]", self.down_modules):
            blocks += [res1, res2]
        blocks += cast("list[ConditionalResidualBlock1D]", list(self.mid_modules))
        for res1, res2, _ in cast("Iterable[_Level]", self.up_modules):
            blocks += [res1, res2]
        return blocks

    def step_embedding(self, timestep: torch.Tensor | int, batch: int, device: torch.device) -> torch.Tensor:
        """e_k (B, E_k) for an int step or (B,) / scalar tensor of steps."""
        k = torch.as_tensor(timestep, device=device)
        if k.ndim == 0:
            k = k.expand(batch)
        if k.shape != (batch,):
            raise ValueError(f"timestep must be a scalar or shape ({batch},), got {tuple(k.shape)}")
        return self.diffusion_step_encoder(k)

    def check_inputs(self, sample: torch.Tensor, global_cond: torch.Tensor | None) -> None:
        if sample.ndim != 3 or sample.shape[-1] != self.input_dim:
            raise ValueError(f"sample must be (B, T, {self.input_dim}), got {tuple(sample.shape)}")
        if sample.shape[1] % self.horizon_multiple:
            raise ValueError(f"horizon {sample.shape[1]} must be a multiple of {self.horizon_multiple}")
        if self.global_cond_dim:
            if global_cond is None or global_cond.shape != (sample.shape[0], self.global_cond_dim):
                got = None if global_cond is None else tuple(global_cond.shape)
                raise ValueError(f"global_cond must be ({sample.shape[0]}, {self.global_cond_dim}), got {got}")

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor | None = None
    ) -> torch.Tensor:
        self.check_inputs(sample, global_cond)
        x = sample.transpose(1, 2)  # (B, D, T): channels first for Conv1d
        feature = self.step_embedding(timestep, sample.shape[0], sample.device)
        if self.global_cond_dim:
            assert global_cond is not None
            feature = torch.cat([feature, global_cond], dim=-1)
        skips = []
        for res1, res2, downsample in cast("Iterable[_Level]", self.down_modules):
            x = res2(res1(x, feature), feature)
            skips.append(x)
            x = downsample(x)
        for mid in self.mid_modules:
            x = mid(x, feature)
        for res1, res2, upsample in cast("Iterable[_Level]", self.up_modules):
            x = torch.cat((x, skips.pop()), dim=1)
            x = upsample(res2(res1(x, feature), feature))
        x = self.final_conv(x)
        return x.transpose(1, 2)
