"""`mof_core.models.fused_norm`: FiLM(Mish(GroupNorm(x))) in one pass equals the torch operators."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mof_core.models import fused_norm, skinny_gemm


def _inputs(e: int, b: int, t: int, c: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    # an offset and a spread per channel: the statistics must be the group's, not zero / one
    x = 3.0 * torch.randn(e, b, t, c, generator=g) + torch.randn(e, 1, 1, c, generator=g) * 5.0
    return x, 1.0 + 0.5 * torch.randn(e * c, generator=g), torch.randn(e * c, generator=g)


def _by_hand(x: torch.Tensor, groups: int, w: torch.Tensor, b: torch.Tensor, eps: float) -> torch.Tensor:
    """GroupNorm then Mish written out per expert with nn.GroupNorm on (B, C, T)."""
    e, c = x.shape[0], x.shape[3]
    out = []
    for k in range(e):
        gn = torch.nn.GroupNorm(groups, c, eps=eps)
        with torch.no_grad():
            gn.weight.copy_(w[k * c : (k + 1) * c])
            gn.bias.copy_(b[k * c : (k + 1) * c])
        out.append(F.mish(gn(x[k].transpose(1, 2))).transpose(1, 2))
    return torch.stack(out)


@pytest.mark.parametrize("shape", [(4, 1, 16, 256), (4, 1, 4, 1024), (2, 3, 8, 64), (3, 2, 5, 40), (1, 1, 1, 16)])
def test_the_fused_pass_equals_the_torch_operators(shape: tuple[int, int, int, int]) -> None:
    e, b, _, c = shape
    groups = 8
    x, w, bias = _inputs(*shape)
    g = torch.Generator().manual_seed(1)
    film = torch.randn(e, b, 2 * c, generator=g)
    with torch.no_grad():
        ref = _by_hand(x, groups, w, bias, 1e-5)
        assert (fused_norm.group_norm_mish_torch(x, groups, w, bias, 1e-5) - ref).abs().max() <= 1e-5
        out = fused_norm.group_norm_mish(x, groups, w, bias, 1e-5)
        assert out.shape == x.shape and out.is_contiguous()
        assert (out - ref).abs().max() <= 2e-6 * (1.0 + float(ref.abs().max()))
        scaled = fused_norm.group_norm_mish(x, groups, w, bias, 1e-5, film, film_scale=True)
        assert (scaled - (film[:, :, None, :c] * ref + film[:, :, None, c:])).abs().max() <= 1e-5 * (1.0 + float(ref.abs().max()))
        shifted = fused_norm.group_norm_mish(x, groups, w, bias, 1e-5, film[..., :c], film_scale=False)
        assert (shifted - (ref + film[:, :, None, :c])).abs().max() <= 1e-5 * (1.0 + float(ref.abs().max()))


def test_a_strided_film_table_column_and_bf16_parameters() -> None:
    """The FiLM columns are a slice of a per-step table (non-contiguous over experts); bf16 affine
    parameters (the bf16 inference path) are read as their fp32 values."""
    e, b, t, c, steps = 4, 2, 8, 128, 3
    x, w, bias = _inputs(e, b, t, c, seed=3)
    table = torch.randn(e, steps, b, 3 * c + 7)  # other blocks' columns around this one's
    film = table[:, 1, :, 5 : 5 + 2 * c]
    wb, bb = w.bfloat16(), bias.bfloat16()
    with torch.no_grad():
        ref = fused_norm.group_norm_mish_torch(x, 8, wb.float(), bb.float(), 1e-5, film.contiguous(), True)
        out = fused_norm.group_norm_mish(x, 8, wb, bb, 1e-5, film, True)
    assert (out - ref).abs().max() <= 1e-5 * (1.0 + float(ref.abs().max()))


def test_mish_over_its_whole_range() -> None:
    """Large inputs (Mish(z) = z, where eᶻ(eᶻ + 2) would overflow) and very negative ones (→ 0):
    one channel per group, whose normalized values γ = 57 stretches to z ∈ [−99, 99]; against
    the same operators in float64."""
    x = torch.linspace(-1.0, 1.0, 4001)[None, None, :, None].repeat(1, 1, 1, 2)
    x[..., 1] = x[..., 1] ** 3  # a second channel (group) with other statistics
    w, b = torch.full((2,), 57.0), torch.tensor([0.0, -3.0])
    with torch.no_grad():
        ref = fused_norm.group_norm_mish_torch(x.double(), 2, w.double(), b.double(), 1e-5)
        out = fused_norm.group_norm_mish(x, 2, w, b, 1e-5)
    assert float(ref.min()) < -0.3 and float(ref.max()) > 90.0  # the range is reached
    assert bool(torch.isfinite(out).all())
    assert bool(((out.double() - ref).abs() <= 2e-6 * (1.0 + ref.abs())).all())


def test_autograd_and_bad_shapes_use_or_refuse_the_torch_path() -> None:
    x, w, bias = _inputs(2, 1, 4, 16)
    w.requires_grad_(True)
    out = fused_norm.group_norm_mish(x, 4, w, bias, 1e-5)
    out.sum().backward()  # the torch path: differentiable
    assert w.grad is not None and bool(torch.isfinite(w.grad).all())
    with pytest.raises(ValueError, match="groups"):
        fused_norm.group_norm_mish(x, 5, w, bias, 1e-5)
    with pytest.raises(ValueError, match="E·C"):
        fused_norm.group_norm_mish(x, 4, w[:-1], bias, 1e-5)
    with pytest.raises(ValueError, match="film must be"):
        fused_norm.group_norm_mish(x, 4, w, bias, 1e-5, torch.zeros(2, 1, 16), film_scale=True)


def test_the_kernel_is_built_on_this_machine() -> None:
    level = skinny_gemm.simd_level()
    if level is None:
        pytest.skip("neither AVX-512F nor AVX2 with FMA on this CPU: the torch operators run")
    available, why = fused_norm.kernel_available()
    assert available, why
    assert why.startswith(level + " ")
