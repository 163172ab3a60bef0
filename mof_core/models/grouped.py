"""Grouped-convolution execution of E U-Net experts: the training path of the frame experts.

`loop_unet` runs the E experts of a batch one after another: 22 convolutions, 17 GroupNorms and
their backward passes per expert, each a small operator whose fixed cost (dispatch, autograd
bookkeeping, oneDNN primitive setup) is a large part of its time at the training shapes
(B = 32, T = 16, 64-128 channels). Here the experts' channels are laid side by side, x ∈
ℝ^{B × E·C × T}, and every layer becomes one grouped operator with E groups:

* Conv1d / ConvTranspose1d with ``groups=E``: group e sees only expert e's C input channels and
  produces its O output channels, with expert e's kernel (the experts' weights concatenated
  along the output / input axis) — exactly E separate convolutions;
* GroupNorm with E·G groups over the E·C channels: group e·G + g is expert e's group g (the
  statistics never mix experts), with the concatenated affine parameters;
* the step-embedding MLP and the FiLM Linears, whose inputs differ per expert (z_e = [e_k, c_e]),
  as batched products over the expert axis; Mish and the FiLM arithmetic are elementwise;
* the U-Net's skip concatenation per expert: (B, E, C, T) ⊕ (B, E, C', T) along C.

The parameters are concatenated on every call with differentiable ``torch.cat`` / ``torch.stack``,
so gradients reach each expert's own parameters (the optimizer, EMA and checkpoints are those of
the per-expert modules). The result equals `loop_unet` to float round-off (tests: outputs and
gradients). For inference at batch 1 the stacked executor (`mof_core.models.batched`) is faster;
this path is for batches, where it cut the experts' forward + backward at the `lowdim` training
shape by ~18 % against the loop on the 2-core CPU (144 → 118 ms).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from mof_core.models.unet1d import ConditionalResidualBlock1D, ConditionalUnet1D, Conv1dBlock


def _conv(x: torch.Tensor, convs: Sequence[nn.Conv1d]) -> torch.Tensor:
    c0 = convs[0]
    weight = torch.cat([c.weight for c in convs])
    bias = torch.cat([cast(torch.Tensor, c.bias) for c in convs])
    return F.conv1d(x, weight, bias, c0.stride, c0.padding, c0.dilation, len(convs))


def _conv_transpose(x: torch.Tensor, convs: Sequence[nn.ConvTranspose1d]) -> torch.Tensor:
    c0 = convs[0]
    weight = torch.cat([c.weight for c in convs])  # (E·C_in, O, κ): grouped along the input axis
    bias = torch.cat([cast(torch.Tensor, c.bias) for c in convs])
    padding = cast("tuple[int, ...]", c0.padding)  # ConvTranspose1d's padding is always numeric
    return F.conv_transpose1d(x, weight, bias, c0.stride, padding, c0.output_padding, len(convs), c0.dilation)


def _group_norm(x: torch.Tensor, norms: Sequence[nn.GroupNorm]) -> torch.Tensor:
    n0 = norms[0]
    return F.group_norm(x, n0.num_groups * len(norms), torch.cat([n.weight for n in norms]),
                        torch.cat([n.bias for n in norms]), n0.eps)  # fmt: skip


def _linear(z: torch.Tensor, linears: Sequence[nn.Linear]) -> torch.Tensor:
    """z (E, B, in) → (E, B, out), expert e through its own Linear."""
    weight = torch.stack([lin.weight for lin in linears])
    bias = torch.stack([lin.bias for lin in linears])
    return torch.baddbmm(bias[:, None, :], z, weight.transpose(1, 2))


def _conv_block(x: torch.Tensor, blocks: Sequence[Conv1dBlock]) -> torch.Tensor:
    conv = _conv(x, [cast(nn.Conv1d, b.block[0]) for b in blocks])
    return F.mish(_group_norm(conv, [cast(nn.GroupNorm, b.block[1]) for b in blocks]))


def _expert_channels(v: torch.Tensor) -> torch.Tensor:
    """(E, B, C) per-expert channel vectors → (B, E·C, 1), broadcast over time."""
    e, b, c = v.shape
    return v.permute(1, 0, 2).reshape(b, e * c, 1)


def _residual_block(x: torch.Tensor, feature: torch.Tensor, blocks: Sequence[ConditionalResidualBlock1D]) -> torch.Tensor:
    b0 = blocks[0]
    out = _conv_block(x, [cast(Conv1dBlock, b.blocks[0]) for b in blocks])
    embed = _linear(F.mish(feature), [cast(nn.Linear, b.cond_encoder[1]) for b in blocks])  # (E, B, F)
    c = b0.out_channels
    if b0.cond_predict_scale:
        out = _expert_channels(embed[..., :c]) * out + _expert_channels(embed[..., c:])
    else:
        out = out + _expert_channels(embed)
    out = _conv_block(out, [cast(Conv1dBlock, b.blocks[1]) for b in blocks])
    if isinstance(b0.residual_conv, nn.Conv1d):
        return out + _conv(x, [cast(nn.Conv1d, b.residual_conv) for b in blocks])
    return out + x


def grouped_unet(
    experts: Sequence[nn.Module], sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor | None
) -> torch.Tensor:
    """`loop_unet`'s contract: sample (E, B, T, D), timestep a scalar or (B,), global_cond
    (E, B, G) → ε (E, B, T, D), expert e evaluated on its own input, as one grouped computation."""
    nets = cast("list[ConditionalUnet1D]", list(experts))
    e, b, t, d = sample.shape
    if e != len(nets):
        raise ValueError(f"sample has {e} expert rows for {len(nets)} experts")
    u0 = nets[0]
    u0.check_inputs(sample[0], None if global_cond is None else global_cond[0])
    if any(net.down_dims != u0.down_dims or net.kernel_size != u0.kernel_size or net.n_groups != u0.n_groups
           or net.global_cond_dim != u0.global_cond_dim for net in nets):  # fmt: skip
        raise ValueError("grouped_unet: the experts must share one architecture")
    k = torch.as_tensor(timestep, device=sample.device)
    k = k.expand(b) if k.ndim == 0 else k
    if k.shape != (b,):
        raise ValueError(f"timestep must be a scalar or shape ({b},), got {tuple(k.shape)}")
    # step embedding e_k = Linear(Mish(Linear(sinusoid(k)))) per expert; z_e = [e_k, c_e]
    sinusoid = u0.diffusion_step_encoder[0](k).expand(e, b, -1)
    h = F.mish(_linear(sinusoid, [cast(nn.Linear, m.diffusion_step_encoder[1]) for m in nets]))
    feature = _linear(h, [cast(nn.Linear, m.diffusion_step_encoder[3]) for m in nets])
    if u0.global_cond_dim:
        assert global_cond is not None
        feature = torch.cat([feature, global_cond], dim=-1)
    x = sample.permute(1, 0, 3, 2).reshape(b, e * d, t)  # (B, E·D, T): expert e's channels at e·D …
    skips = []
    for level in range(len(u0.down_modules)):
        levels = [cast(nn.ModuleList, m.down_modules[level]) for m in nets]
        x = _residual_block(x, feature, [cast(ConditionalResidualBlock1D, lv[0]) for lv in levels])
        x = _residual_block(x, feature, [cast(ConditionalResidualBlock1D, lv[1]) for lv in levels])
        skips.append(x)
        if not isinstance(levels[0][2], nn.Identity):
            x = _conv(x, [cast(nn.Conv1d, lv[2].conv) for lv in levels])
    for i in range(len(u0.mid_modules)):
        x = _residual_block(x, feature, [cast(ConditionalResidualBlock1D, m.mid_modules[i]) for m in nets])
    for level in range(len(u0.up_modules)):
        levels = [cast(nn.ModuleList, m.up_modules[level]) for m in nets]
        skip = skips.pop()
        n = x.shape[-1]
        x = torch.cat((x.view(b, e, -1, n), skip.view(b, e, -1, n)), dim=2).reshape(b, -1, n)  # per expert
        x = _residual_block(x, feature, [cast(ConditionalResidualBlock1D, lv[0]) for lv in levels])
        x = _residual_block(x, feature, [cast(ConditionalResidualBlock1D, lv[1]) for lv in levels])
        if not isinstance(levels[0][2], nn.Identity):
            x = _conv_transpose(x, [cast(nn.ConvTranspose1d, lv[2].conv) for lv in levels])
    x = _conv_block(x, [cast(Conv1dBlock, m.final_conv[0]) for m in nets])
    x = _conv(x, [cast(nn.Conv1d, m.final_conv[1]) for m in nets])
    return x.view(b, e, d, t).permute(1, 0, 3, 2)
