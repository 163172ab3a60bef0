"""Stacked-expert execution: all frame experts of one denoising step as one batched computation.

MoF evaluates E expert denoisers on the same step (eq. 1). Run one after another, each is a
sequence of skinny matrix products (batch 1, horizon ≤ 32) whose cost is reading its weights;
the loop also pays the per-operator overhead E times. Here the experts' weights are stacked
along a leading expert axis and every layer becomes one batched product over that axis,
Y_e = X_e W_eᵀ + b_e (`mof_core.models.skinny_gemm.batched_linear`: a streaming AVX-512 or
AVX2 kernel for the skinny inference case, ``torch.baddbmm`` otherwise):

* Conv1d (kernel κ, stride s, padding p) as im2col: y_e = unfold(x_e) W_eᵀ + b_e with
  W_e ∈ ℝ^{O×Cκ} and unfold(x_e) ∈ ℝ^{BT'×Cκ} (`skinny_gemm.batched_conv1d`: where a kernel
  runs, it builds the unfold rows itself from the unpadded x);
* ConvTranspose1d (κ=4, s=2, p=1, Diffusion Policy's upsampler) as one product
  Y_e = x_e W_e ∈ ℝ^{BT×O×4} followed by the overlap-add
  y[2t] = Y₁[t] + Y₃[t−1],  y[2t+1] = Y₂[t] + Y₀[t+1];
* GroupNorm per (expert, sample, group) over (channels of the group, time), with the Mish
  after it and the FiLM after that in one pass (`fused_norm.group_norm_mish`);
* FiLM: all residual blocks' conditioning Linears are one stacked matrix, so the FiLM
  parameters of every denoising step of a chunk are one product per chunk (`film_table`)
  instead of one small product per block per step. This is exact: the FiLM input
  z_k = [e_k, c] depends on the step only through the step embedding. `StackedDiT` does the
  same for the DiT's adaLN modulations.

Activations use the layout (E, B, T, C) (channels last), so each product's output is the next
layer's input. The per-expert loop (`loop_unet`) is the reference; the stacked executors equal
it to float round-off (tests: ≤ 1e-4 in fp32).

One copy of the weights. Without autograd (inference) the stacked tensors *are* the weights:
the first build allocates one (E, …) tensor per layer (per group of concatenated layers for
the FiLM / adaLN tables), copies the experts' parameters in and rebinds every expert
parameter's ``.data`` to its view (``S[e]``, a row slice of a concatenation, or a permuted view
for the transposed convolution, stored as (E, O, 4, C)). The per-expert modules, the optimizer,
``state_dict`` / ``load_state_dict`` and checkpoints keep working on the same memory (in-place
updates are seen by both); a later build finds the views already in place and copies nothing.
On the CPU a stacked tensor of 4 MiB or more is allocated in transparent huge pages
(`mof_core.models.huge_pages`): the products stream it every step, and 2 MiB pages read it
~10 % faster (paper config, 1 thread: the kernel products of a bf16 chunk 886 → 787 ms).
Anything that replaces a parameter's storage (``.to(device)``, ``load_state_dict(assign=True)``)
changes its address, which the cache key notices: the next build stacks again. With gradients
enabled the stacked tensors are ``torch.stack`` of the parameters (differentiable, a fresh copy
per call), so gradients flow to every expert's own parameters.

bf16 (`StackedUnet1D.bind(torch.bfloat16)`): the stacked weights are stored in bf16 (the
experts' parameters then are bf16 views too); each product multiplies the bf16 weights by its
fp32 input with fp32 accumulation and returns fp32 (`skinny_gemm.batched_linear`; its torch
fallback rounds the input to bf16 first), so activations, normalisations and the FiLM
arithmetic between products stay fp32.
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Iterator, Sequence
from typing import Any, Generic, TypedDict, TypeVar, cast

import torch
import torch.nn.functional as F
from torch import nn

from mof_core.models.dit import DiTBlock, DiTDenoiser
from mof_core.models.fused_norm import group_norm_mish
from mof_core.models.huge_pages import empty_huge_pages
from mof_core.models.skinny_gemm import batched_conv1d, batched_linear
from mof_core.models.unet1d import ConditionalResidualBlock1D, ConditionalUnet1D, Conv1dBlock


def loop_unet(
    experts: Sequence[nn.Module], sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor | None
) -> torch.Tensor:
    """Reference: run each expert on its own input. sample (E, B, T, D), global_cond (E, B, G)."""
    if sample.shape[0] != len(experts):
        raise ValueError(f"sample has {sample.shape[0]} expert rows for {len(experts)} experts")
    dtype = next(experts[0].parameters()).dtype
    if dtype == sample.dtype:
        outs = [m(sample[e], timestep, None if global_cond is None else global_cond[e]) for e, m in enumerate(experts)]
        return torch.stack(outs)
    # low-precision experts (bf16 inference, the naive reference path): autocast runs their
    # products in the weights' dtype; the result comes back in the state's dtype
    with torch.autocast(sample.device.type, dtype=dtype):
        outs = [m(sample[e], timestep, None if global_cond is None else global_cond[e]) for e, m in enumerate(experts)]
    return torch.stack(outs).to(sample.dtype)


def _check_same_architecture(experts: Sequence[nn.Module]) -> None:
    if not experts:
        raise ValueError("need at least one expert")
    ref = [(n, p.shape) for n, p in experts[0].named_parameters()]
    for i, m in enumerate(experts[1:], start=1):
        if [(n, p.shape) for n, p in m.named_parameters()] != ref:
            raise ValueError(f"expert {i} does not have the same architecture as expert 0")


def timesteps_per_sample(timestep: torch.Tensor | int, batch: int) -> torch.Tensor:
    """The diffusion step of each of `batch` samples: a scalar is broadcast, (batch,) kept."""
    k = torch.as_tensor(timestep).reshape(-1)
    if k.numel() == 1:
        k = k.expand(batch)
    if k.numel() != batch:
        raise ValueError(f"timestep must be a scalar or have one entry per sample ({batch}), got {k.numel()}")
    return k

def _contiguous_strides(shape: Sequence[int]) -> tuple[int, ...]:
    strides, acc = [], 1
    for n in reversed(shape):
        strides.append(acc)
        acc *= max(n, 1)
    return tuple(reversed(strides))


def _inverse(perm: tuple[int, ...]) -> tuple[int, ...]:
    return tuple(sorted(range(len(perm)), key=lambda i: perm[i]))


class _Source:
    """Where a build takes its (E, …) stacked tensors from (see the module docstring).

    ``alias``: the stacked tensor is the storage and the experts' parameters are rebound to views
    of it (no autograd; ``dtype`` converts on the way); otherwise ``torch.stack`` / ``torch.cat``
    of the parameters (differentiable). ``cat(per_expert, to_stored)``: expert e's parameters
    p_{e,j}, each permuted by ``to_stored`` to (F_j, …), concatenated along their first axis →
    (E, Σ F_j, …). ``tensors`` lists every stacked tensor built (for the memory accounting).

    Experts built on the ``meta`` device (a loader that fills the weights afterwards, so the
    weights are never allocated twice) get their stacked tensors allocated uninitialised on
    ``device`` and new Parameter objects that view into them (``owners`` finds where each lives)."""

    def __init__(self, alias: bool, dtype: torch.dtype | None = None, device: torch.device | str = "cpu",
                 owners: dict[int, tuple[nn.Module, str]] | None = None) -> None:
        self.alias = alias
        self.dtype = dtype
        self.device = torch.device(device)
        self.owners = owners or {}
        self.tensors: list[torch.Tensor] = []

    def stack(self, params: Sequence[torch.Tensor], to_stored: tuple[int, ...] | None = None) -> torch.Tensor:
        return self.cat([[p] for p in params], to_stored)

    def cat(self, per_expert: Sequence[Sequence[torch.Tensor]], to_stored: tuple[int, ...] | None = None) -> torch.Tensor:
        perm = to_stored or tuple(range(per_expert[0][0].ndim))
        if not self.alias:
            rows = [torch.cat([p.permute(perm) for p in ps]) if len(ps) > 1 else ps[0].permute(perm) for ps in per_expert]
            return torch.stack(rows)
        out = self._existing(per_expert, perm)
        if out is None:
            out = self._bind(per_expert, perm)
        self.tensors.append(out)
        return out

    def _layout(self, per_expert: Sequence[Sequence[torch.Tensor]], perm: tuple[int, ...]) -> tuple[tuple[int, ...], list[int]]:
        stored = [p.permute(perm).shape for p in per_expert[0]]
        sizes = [sh[0] for sh in stored]
        return (len(per_expert), sum(sizes), *stored[0][1:]), sizes

    def _existing(self, per_expert: Sequence[Sequence[torch.Tensor]], perm: tuple[int, ...]) -> torch.Tensor | None:
        """The stacked tensor the parameters already view into in this layout, or None."""
        p0 = per_expert[0][0].detach()
        dtype = self.dtype or p0.dtype
        q = p0.permute(perm)
        if p0.dtype != dtype or p0.device.type == "meta" or not q.is_contiguous():
            return None
        shape, sizes = self._layout(per_expert, perm)
        try:
            stacked = torch.as_strided(q, shape, _contiguous_strides(shape), q.storage_offset())
        except RuntimeError:  # beyond the storage: not stacked
            return None
        base, inv = stacked.untyped_storage().data_ptr(), _inverse(perm)
        for e, ps in enumerate(per_expert):
            off = 0
            for p, n in zip(ps, sizes):
                v = stacked[e, off : off + n].permute(inv)
                if (p.untyped_storage().data_ptr() != base or p.data_ptr() != v.data_ptr() or p.stride() != v.stride()
                        or p.shape != v.shape or p.dtype != dtype):
                    return None
                off += n
        return stacked

    def _bind(self, per_expert: Sequence[Sequence[torch.Tensor]], perm: tuple[int, ...]) -> torch.Tensor:
        """Allocate the stacked tensor, copy the parameters in, rebind them to its views."""
        p0 = per_expert[0][0]
        shape, sizes = self._layout(per_expert, perm)
        device = self.device if p0.is_meta else p0.device
        dtype = self.dtype or p0.dtype
        # on the CPU in huge pages: the skinny products stream these weights every step (huge_pages)
        stacked = empty_huge_pages(shape, dtype) if device.type == "cpu" else torch.empty(shape, dtype=dtype, device=device)
        inv = _inverse(perm)
        for e, ps in enumerate(per_expert):
            off = 0
            for p, n in zip(ps, sizes):
                block = stacked[e, off : off + n]
                if p.is_meta:  # nothing to copy; a meta tensor cannot take real data: a new Parameter
                    module, name = self.owners[id(p)]
                    module._parameters[name] = nn.Parameter(block.permute(inv), requires_grad=p.requires_grad)
                else:
                    block.copy_(p.detach().permute(perm))
                    p.data = block.permute(inv)  # the parameter object (optimizer, state_dict) stays
                off += n
        return stacked


class _Conv:
    """Stacked Conv1d weights as a linear map of im2col patches: W (E, O, C·κ), b (E, O)."""

    def __init__(self, convs: Sequence[nn.Conv1d], src: _Source) -> None:
        c0 = convs[0]
        # the U-Net's convolutions all have numeric padding (a tuple; never 'same'/'valid')
        self.kernel, self.stride, self.padding = c0.kernel_size[0], c0.stride[0], cast(int, c0.padding[0])
        w = src.stack([c.weight for c in convs])  # (E, O, C, κ)
        self.weight = w.reshape(w.shape[0], w.shape[1], -1)  # a view when aliased (contiguous)
        self.bias = src.stack([c.bias for c in convs])  # type: ignore[misc]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """x (E, B, T, C) → (E, B, T', O)."""
        return batched_conv1d(x, self.weight, self.bias, self.kernel, self.stride, self.padding)


class _ConvTranspose:
    """Stacked ConvTranspose1d(C, O, 4, 2, 1): W (E, O·4, C) then the overlap-add."""

    def __init__(self, convs: Sequence[nn.ConvTranspose1d], src: _Source) -> None:
        c0 = convs[0]
        if (c0.kernel_size[0], c0.stride[0], c0.padding[0], c0.output_padding[0]) != (4, 2, 1, 0):
            raise ValueError("stacked ConvTranspose1d supports kernel 4, stride 2, padding 1 only")
        # stored as (E, O, 4, C_in): the parameter (C_in, O, 4) is a permuted view of its row
        w = src.stack([c.weight for c in convs], to_stored=(1, 2, 0))
        self.out = w.shape[1]
        self.weight = w.reshape(w.shape[0], self.out * 4, w.shape[3])
        self.bias = src.stack([c.bias for c in convs])[:, None, None, :]  # type: ignore[misc]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """x (E, B, T, C) → (E, B, 2T, O)."""
        e, b, t, c = x.shape
        y = batched_linear(x.reshape(e, b * t, c), self.weight, None).view(e, b, t, self.out, 4)
        even = y[..., 1] + F.pad(y[..., 3], (0, 0, 1, 0))[:, :, :t]
        odd = y[..., 2] + F.pad(y[:, :, 1:, :, 0], (0, 0, 0, 1))
        return torch.stack((even, odd), dim=3).reshape(e, b, 2 * t, self.out) + self.bias


class _GroupNorm:
    """Stacked GroupNorm parameters over (E, B, T, C): statistics per (e, b, group) over
    (T, C/G); the affine parameters the experts' concatenated (E·C,) weights (views when aliased).
    Applied with the Mish after it (and the FiLM after that) by `fused_norm.group_norm_mish`:
    one pass over the activations instead of the permuted ``F.group_norm``, the copy back to
    channels-last, ``F.mish`` and ``torch.addcmul``."""

    def __init__(self, norms: Sequence[nn.GroupNorm], src: _Source) -> None:
        self.groups, self.eps = norms[0].num_groups, norms[0].eps
        self.weight = src.stack([n.weight for n in norms]).reshape(-1)  # (E·C,), a view when aliased
        self.bias = src.stack([n.bias for n in norms]).reshape(-1)


class _ConvBlock:
    def __init__(self, blocks: Sequence[Conv1dBlock], src: _Source) -> None:
        self.conv = _Conv([b.block[0] for b in blocks], src)  # type: ignore[misc]
        self.norm = _GroupNorm([b.block[1] for b in blocks], src)  # type: ignore[misc]

    def __call__(self, x: torch.Tensor, film: torch.Tensor | None = None, film_scale: bool = False) -> torch.Tensor:
        """Mish(GroupNorm(conv(x))), then FiLM with ``film`` (E, B, C or 2C) when given."""
        n = self.norm
        return group_norm_mish(self.conv(x), n.groups, n.weight, n.bias, n.eps, film, film_scale)


class _ResBlock:
    def __init__(self, blocks: Sequence[ConditionalResidualBlock1D], film_offset: int, src: _Source) -> None:
        self.block0 = _ConvBlock([b.blocks[0] for b in blocks], src)  # type: ignore[misc]
        self.block1 = _ConvBlock([b.blocks[1] for b in blocks], src)  # type: ignore[misc]
        self.out_channels = blocks[0].out_channels
        self.scale = blocks[0].cond_predict_scale
        self.film_width = self.out_channels * (2 if self.scale else 1)
        self.film_offset = film_offset
        self.residual = _Conv([b.residual_conv for b in blocks], src) if isinstance(blocks[0].residual_conv, nn.Conv1d) else None  # type: ignore[misc]

    def __call__(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (E, B, T, C); film (E, B, F_total) FiLM table of this step (this block reads its columns:
        the scale then the bias with ``cond_predict_scale``, else the bias)."""
        out = self.block0(x, film[:, :, self.film_offset : self.film_offset + self.film_width], self.scale)
        out = self.block1(out)
        return out + (x if self.residual is None else self.residual(x))


class _UnetWeights(TypedDict):
    """`StackedUnet1D`'s stacked weights (see `StackedUnet1D._build`)."""

    res: list[_ResBlock]
    film_w: torch.Tensor
    film_b: torch.Tensor
    step_w1: torch.Tensor
    step_b1: torch.Tensor
    step_w2: torch.Tensor
    step_b2: torch.Tensor
    down: list[_Conv]
    up: list[_ConvTranspose]
    final_block: _ConvBlock
    final_conv: _Conv


_Expert = TypeVar("_Expert", bound=nn.Module)

#: Bumped whenever any module anywhere registers a submodule or a parameter (torch's global
#: registration hooks: ``setattr``, ``add_module``, ``register_parameter``). While it is unchanged,
#: the experts' modules that hold parameters are the ones listed last time, so the cache check
#: (every step) reads their parameters from that list instead of walking the module tree with
#: ``parameters()``, which took a fifth of a chunk's CPU time (the main job's 4-expert U-Net
#: policy, one thread: 191 → 152 and 88 → 70 ms a chunk without it, two interleaved runs on a
#: loaded 2-core machine).
_registrations = [0]


def _count_registration(*_args: object) -> None:
    _registrations[0] += 1


nn.modules.module.register_module_module_registration_hook(_count_registration)
nn.modules.module.register_module_parameter_registration_hook(_count_registration)


class _StackedExperts(Generic[_Expert]):
    """The cache and the one-copy binding shared by `StackedUnet1D` and `StackedDiT`."""

    def __init__(self, experts: Sequence[_Expert], dtype: torch.dtype | None = None) -> None:
        _check_same_architecture(experts)
        self.experts: list[_Expert] = list(experts)
        #: the stored dtype of the stacked weights (None: the parameters' own)
        self.dtype = dtype
        self._cache_key: tuple[tuple[int, torch.dtype], ...] | None = None
        self._weights: Any = None
        self._stacked: list[torch.Tensor] = []
        #: the experts' modules with parameters, as of registration count ``_modules_at`` (`_param_key`)
        self._modules: list[nn.Module] | None = None
        self._modules_at = -1
        #: the weights `pinned` checked on entry (None outside a pinned block)
        self._pinned: Any = None

    def __deepcopy__(self, memo: dict[int, object]) -> Any:
        # a copied policy (EMA) gets an executor over its own copied experts, without the cache
        return type(self)([copy.deepcopy(m, memo) for m in self.experts], self.dtype)

    @property
    def n_experts(self) -> int:
        return len(self.experts)

    def _param_key(self) -> tuple[tuple[int, torch.dtype], ...]:
        # aliased storage: in-place updates are seen without a rebuild; only a replaced storage
        # (new address) or dtype needs one. The module list is re-read only after a submodule or
        # parameter was registered somewhere; each module's parameters are read live from its
        # ``_parameters``, so a replaced Parameter object is seen however it was put there (a
        # meta build, or ``Module.to`` with overwritten parameters, write the dict directly).
        if self._modules is None or self._modules_at != _registrations[0]:
            self._modules = [mod for m in self.experts for mod in m.modules() if mod._parameters]
            self._modules_at = _registrations[0]
        return tuple((p.data_ptr(), p.dtype) for mod in self._modules for p in mod._parameters.values() if p is not None)

    def _build(self, src: _Source) -> Any:
        raise NotImplementedError

    @contextlib.contextmanager
    def pinned(self) -> Iterator[None]:
        """Within the block (no autograd), the stacked weights are checked once, at entry:
        later `_cached` calls return them without re-reading every parameter's address (the
        cache key, ~0.35 ms for the `lowdim` experts' 400 parameters; one denoising loop asks
        for the weights 19 times). Nothing may replace a parameter's storage inside it."""
        previous = self._pinned
        self._pinned = self._cached()
        try:
            yield
        finally:
            self._pinned = previous

    def _cached(self, device: torch.device | str = "cpu") -> Any:
        if torch.is_grad_enabled():
            return self._build(_Source(alias=False))
        if self._pinned is not None:
            return self._pinned
        key = self._param_key()
        if self._weights is None or key != self._cache_key:
            self._weights, self._stacked = None, []  # drop the old stacked tensors before building
            owners = {id(p): (mod, name) for m in self.experts for mod in m.modules()
                      for name, p in mod._parameters.items() if p is not None and p.is_meta}
            src = _Source(alias=True, dtype=self.dtype, device=device, owners=owners)
            self._weights = self._build(src)
            self._stacked = src.tensors
            self._cache_key = self._param_key()
        return self._weights

    def bind(self, dtype: torch.dtype | None = None, device: torch.device | str = "cpu") -> None:
        """Make the stacked tensors the experts' storage now, stored in `dtype` (None: keep).
        Experts on the meta device get uninitialised storage on `device` (fill it afterwards)."""
        self.dtype = dtype
        with torch.no_grad():
            self._weights, self._cache_key = None, None
            self._cached(device)

    def stacked_bytes(self) -> int:
        """Bytes of the stacked tensors (after a build without autograd): the experts' weights."""
        return sum(t.numel() * t.element_size() for t in self._stacked)


class StackedUnet1D(_StackedExperts[ConditionalUnet1D]):
    """E `ConditionalUnet1D` experts of one architecture, evaluated as one batched computation.

    ``film_table(timesteps, global_cond)`` precomputes the FiLM parameters of every block for a
    set of steps (E, F_total, S, B); ``forward(sample, film_step)`` runs one denoising step with
    the table's column for that step. ``__call__(sample, timestep, global_cond)`` does both.
    """

    def __init__(self, experts: Sequence[ConditionalUnet1D], dtype: torch.dtype | None = None) -> None:
        super().__init__(experts, dtype)

    # ------------------------------------------------------------------ weights
    def _build(self, src: _Source) -> _UnetWeights:
        ex = self.experts
        u0 = ex[0]
        blocks_per_expert = [m.residual_blocks() for m in ex]
        res: list[_ResBlock] = []
        offset = 0
        for j in range(len(blocks_per_expert[0])):
            res.append(_ResBlock([bpe[j] for bpe in blocks_per_expert], offset, src))
            offset += res[-1].film_width
        film = [[cast(nn.Linear, b.cond_encoder[1]) for b in bpe] for bpe in blocks_per_expert]
        enc = [m.diffusion_step_encoder for m in ex]
        return {
            "res": res,
            "film_w": src.cat([[lin.weight for lin in fe] for fe in film]),  # (E, F_total, cond_dim)
            "film_b": src.cat([[lin.bias for lin in fe] for fe in film]),  # (E, F_total)
            "step_w1": src.stack([cast(nn.Linear, s[1]).weight for s in enc]),
            "step_b1": src.stack([cast(nn.Linear, s[1]).bias for s in enc]),
            "step_w2": src.stack([cast(nn.Linear, s[3]).weight for s in enc]),
            "step_b2": src.stack([cast(nn.Linear, s[3]).bias for s in enc]),
            "down": [_Conv([m.down_modules[i][2].conv for m in ex], src) for i in range(len(u0.down_modules) - 1)],  # type: ignore[index]
            "up": [_ConvTranspose([m.up_modules[i][2].conv for m in ex], src) for i in range(len(u0.up_modules))],  # type: ignore[index]
            "final_block": _ConvBlock([m.final_conv[0] for m in ex], src),  # type: ignore[misc]
            "final_conv": _Conv([m.final_conv[1] for m in ex], src),  # type: ignore[misc]
        }

    def weights(self) -> _UnetWeights:
        return cast(_UnetWeights, self._cached())

    # ------------------------------------------------------------------ computation

    def _step_embeddings(self, timesteps: torch.Tensor) -> torch.Tensor:
        """(N,) steps → (E, N, E_k) every expert's step embedding."""
        w = self.weights()
        sin = self.experts[0].diffusion_step_encoder[0](timesteps.to(w["step_w1"].device))
        sin = sin.expand(self.n_experts, -1, -1)
        h = F.mish(batched_linear(sin, w["step_w1"], w["step_b1"]))
        return batched_linear(h, w["step_w2"], w["step_b2"])

    def _film(self, emb: torch.Tensor, cond: torch.Tensor | None) -> torch.Tensor:
        """FiLM columns (E, N, F_total) from z = [e, c]: emb (E, N, E_k), cond (E, N, G)."""
        w = self.weights()
        z = emb if cond is None else torch.cat([emb, cond], dim=-1)
        return batched_linear(F.mish(z), w["film_w"], w["film_b"])

    def _check_cond(self, global_cond: torch.Tensor | None) -> None:
        g = self.experts[0].global_cond_dim
        if g and (global_cond is None or global_cond.ndim != 3 or global_cond.shape[0] != self.n_experts or global_cond.shape[2] != g):
            got = None if global_cond is None else tuple(global_cond.shape)
            raise ValueError(f"global_cond must be ({self.n_experts}, B, {g}), got {got}")

    def film_table(self, timesteps: torch.Tensor, global_cond: torch.Tensor | None) -> torch.Tensor:
        """FiLM parameters (E, S, B, F_total) for steps (S,) and conditioning (E, B, G): every
        denoising step of a chunk in one product."""
        self._check_cond(global_cond)
        timesteps = torch.as_tensor(timesteps).reshape(-1)
        s, e = timesteps.shape[0], self.n_experts
        b = 1 if global_cond is None else global_cond.shape[1]
        emb = self._step_embeddings(timesteps)  # (E, S, E_k)
        emb = emb[:, :, None, :].expand(e, s, b, emb.shape[-1]).reshape(e, s * b, -1)
        cond = None if global_cond is None else global_cond[:, None].expand(e, s, b, global_cond.shape[-1]).reshape(e, s * b, -1)
        return self._film(emb, cond).view(e, s, b, -1)

    def film_per_sample(self, timesteps: torch.Tensor, global_cond: torch.Tensor | None) -> torch.Tensor:
        """FiLM parameters (E, B, F_total) for one step per sample, timesteps (B,) (training)."""
        self._check_cond(global_cond)
        timesteps = torch.as_tensor(timesteps).reshape(-1)
        if global_cond is not None and global_cond.shape[1] != timesteps.shape[0]:
            raise ValueError(f"{timesteps.shape[0]} timesteps for a batch of {global_cond.shape[1]}")
        return self._film(self._step_embeddings(timesteps), global_cond)

    def forward(self, sample: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """One step: sample (E, B, T, D), film (E, B, F_total) → ε (E, B, T, D)."""
        w = self.weights()
        u0 = self.experts[0]
        e, _, t, d = sample.shape
        if e != self.n_experts or d != u0.input_dim or t % u0.horizon_multiple:
            raise ValueError(f"sample must be ({self.n_experts}, B, T, {u0.input_dim}) with T a multiple of "
                             f"{u0.horizon_multiple}, got {tuple(sample.shape)}")
        x = sample
        res: list[_ResBlock] = w["res"]
        n_down = len(u0.down_modules)
        skips = []
        i = 0
        for level in range(n_down):
            x = res[i + 1](res[i](x, film), film)
            i += 2
            skips.append(x)
            if level < n_down - 1:
                x = w["down"][level](x)
        for _ in range(2):
            x = res[i](x, film)
            i += 1
        for level in range(len(u0.up_modules)):
            x = torch.cat((x, skips.pop()), dim=-1)
            x = res[i + 1](res[i](x, film), film)
            i += 2
            x = w["up"][level](x)
        return w["final_conv"](w["final_block"](x))

    def __call__(self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor | None) -> torch.Tensor:
        """Same contract as `loop_unet`: timestep a scalar or one per sample (B,)."""
        return self.forward(sample, self.film_per_sample(timesteps_per_sample(timestep, sample.shape[1]), global_cond))


class StackedDiT(_StackedExperts[DiTDenoiser]):
    """E `DiTDenoiser` experts of one architecture as one batched computation.

    The adaLN modulations of every block depend on the step only through c = e_k + W_c o, so
    (as for the U-Net's FiLM) the modulations of all blocks for all steps of a chunk are one
    product per chunk (`film_table`, (E, S, B, 6·d·L + 2·d)); a step then runs the token path
    only: per layer the stacked qkv / attention-output / MLP products over E and the attention
    as one batched product over (expert, sample, head).
    """

    def __init__(self, experts: Sequence[DiTDenoiser], dtype: torch.dtype | None = None) -> None:
        super().__init__(experts, dtype)

    def _build(self, src: _Source) -> dict[str, Any]:
        ex = self.experts

        def lin(get: Any) -> tuple[torch.Tensor, torch.Tensor]:
            mods = [get(m) for m in ex]
            return src.stack([m.weight for m in mods]), src.stack([m.bias for m in mods])

        def ada(m: DiTDenoiser, i: int) -> nn.Linear:
            """Block i's adaLN modulation Linear."""
            return cast(nn.Linear, cast(DiTBlock, m.blocks[i]).adaLN_modulation[1])

        def final(m: DiTDenoiser) -> nn.Linear:
            return cast(nn.Linear, m.final_modulation[1])

        n_layers = len(ex[0].blocks)
        mods = [[ada(m, i) for i in range(n_layers)] + [final(m)] for m in ex]
        mod_w = src.cat([[lin.weight for lin in ms] for ms in mods])
        mod_b = src.cat([[lin.bias for lin in ms] for ms in mods])
        return {
            "step1": lin(lambda m: m.step_encoder[1]), "step2": lin(lambda m: m.step_encoder[3]),
            "cond": lin(lambda m: m.cond_proj) if ex[0].cond_proj is not None else None,
            "mod": (mod_w, mod_b),
            "input": lin(lambda m: m.input_proj), "pos": src.stack([m.pos_emb for m in ex])[:, 0],
            "output": lin(lambda m: m.output_proj),
            "blocks": [
                {"qkv": lin(lambda m, i=i: m.blocks[i].qkv), "out": lin(lambda m, i=i: m.blocks[i].attn_out),
                 "mlp1": lin(lambda m, i=i: m.blocks[i].mlp[0]), "mlp2": lin(lambda m, i=i: m.blocks[i].mlp[2])}
                for i in range(n_layers)
            ],
        }

    def weights(self) -> dict[str, Any]:
        return cast("dict[str, Any]", self._cached())

    def _modulations(self, timesteps: torch.Tensor, cond: torch.Tensor | None) -> torch.Tensor:
        """timesteps (N,), cond (E, N, G) → (E, N, 6dL + 2d) all adaLN parameters."""
        w = self.weights()
        e = self.n_experts
        sin = self.experts[0].step_encoder[0](timesteps.to(w["pos"].device)).expand(e, -1, -1)
        c = batched_linear(F.silu(batched_linear(sin, *w["step1"])), *w["step2"])
        if w["cond"] is not None:
            if cond is None or cond.shape[0] != e:
                raise ValueError(f"global_cond must be ({e}, B, {self.experts[0].global_cond_dim})")
            c = c + batched_linear(cond, *w["cond"])
        return batched_linear(F.silu(c), *w["mod"])

    def film_table(self, timesteps: torch.Tensor, global_cond: torch.Tensor | None) -> torch.Tensor:
        """(E, S, B, F) adaLN parameters for steps (S,) and conditioning (E, B, G)."""
        timesteps = torch.as_tensor(timesteps).reshape(-1)
        s, e = timesteps.shape[0], self.n_experts
        b = 1 if global_cond is None else global_cond.shape[1]
        k = timesteps[:, None].expand(s, b).reshape(-1)
        cond = None if global_cond is None else global_cond[:, None].expand(e, s, b, global_cond.shape[-1]).reshape(e, s * b, -1)
        return self._modulations(k, cond).view(e, s, b, -1)

    def film_per_sample(self, timesteps: torch.Tensor, global_cond: torch.Tensor | None) -> torch.Tensor:
        return self._modulations(torch.as_tensor(timesteps).reshape(-1), global_cond)

    def forward(self, sample: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """One step: sample (E, B, T, D), film (E, B, F) → ε (E, B, T, D)."""
        w = self.weights()
        d0 = self.experts[0]
        e, b, t, _ = sample.shape
        if e != self.n_experts or tuple(sample.shape[2:]) != (d0.horizon, d0.input_dim):
            raise ValueError(f"sample must be ({self.n_experts}, B, {d0.horizon}, {d0.input_dim}), got {tuple(sample.shape)}")
        d = w["pos"].shape[-1]
        h = cast(DiTBlock, d0.blocks[0]).n_heads
        x = batched_linear(sample.reshape(e, b * t, -1), *w["input"]).view(e, b, t, d) + w["pos"][:, None]
        for i, blk in enumerate(w["blocks"]):
            m = film[:, :, None, 6 * d * i : 6 * d * (i + 1)]
            s1, g1, a1, s2, g2, a2 = m.chunk(6, dim=-1)
            y = F.layer_norm(x, (d,), eps=1e-6) * (1 + g1) + s1
            q, k, v = batched_linear(y.reshape(e, b * t, d), *blk["qkv"]).view(e, b, t, 3, h, d // h).permute(3, 0, 1, 4, 2, 5).unbind(0)
            att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // h), dim=-1)  # (E, B, h, T, T)
            o = (att @ v).permute(0, 1, 3, 2, 4).reshape(e, b * t, d)
            x = x + a1 * batched_linear(o, *blk["out"]).view(e, b, t, d)
            y = F.layer_norm(x, (d,), eps=1e-6) * (1 + g2) + s2
            y = F.gelu(batched_linear(y.reshape(e, b * t, d), *blk["mlp1"]), approximate="tanh")
            x = x + a2 * batched_linear(y, *blk["mlp2"]).view(e, b, t, d)
        n = len(w["blocks"])
        shift, scale = film[:, :, None, 6 * d * n :].chunk(2, dim=-1)
        y = F.layer_norm(x, (d,), eps=1e-6) * (1 + scale) + shift
        return batched_linear(y.reshape(e, b * t, d), *w["output"]).view(e, b, t, -1)

    def __call__(self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor | None) -> torch.Tensor:
        return self.forward(sample, self.film_per_sample(timesteps_per_sample(timestep, sample.shape[1]), global_cond))
