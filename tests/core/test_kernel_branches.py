"""Each kernel source has an AVX-512F and an AVX2 + FMA branch (`skinny_gemm.simd_level`); the
library a machine loads holds one. Both branches must compute the same products wherever the
CPU can run them: here the native build, and on an AVX-512 CPU also the AVX2 branch, compiled
with ``-mno-avx512f`` (an AVX2-only CPU cannot run the AVX-512 branch, so it checks its own).
Each build is called directly and compared with torch: the fp32 and bf16-weight products
(every row / column / K remainder), the fused convolution, and GroupNorm → Mish → FiLM."""

from __future__ import annotations

import ctypes
import shutil
from pathlib import Path

import pytest
import torch

from mof_core.models import fused_norm, skinny_gemm

LEVEL = skinny_gemm.simd_level()
#: (extra flags, the vector width that build must report)
BUILDS = [((), 16 if LEVEL == "avx512" else 8)] + ([(("-mno-avx512f",), 8)] if LEVEL == "avx512" else [])

pytestmark = [
    pytest.mark.skipif(LEVEL is None, reason="neither AVX-512F nor AVX2 with FMA on this CPU"),
    pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler"),
]


def _library(source: str, symbol: str, argtypes: list[type], more: dict[str, list[type]], flags: tuple[str, ...],
             cache: Path, monkeypatch: pytest.MonkeyPatch) -> ctypes.CDLL:
    monkeypatch.setenv("MOF_KERNEL_CACHE", str(cache))
    return skinny_gemm._build(source, symbol, argtypes, {**more, "mof_kernel_lanes": []}, extra_flags=flags)


@pytest.mark.parametrize(("flags", "lanes"), BUILDS)
def test_both_linear_kernels_of_each_branch_equal_torch(flags: tuple[str, ...], lanes: int, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    fp32 = _library(skinny_gemm._SOURCE, "mof_batched_linear", skinny_gemm._LINEAR_ARGTYPES,
                    {"mof_batched_conv1d": skinny_gemm._CONV_ARGTYPES}, flags, tmp_path, monkeypatch)
    bf16 = _library(skinny_gemm._SOURCE_BF16, "mof_batched_linear_bf16", skinny_gemm._LINEAR_ARGTYPES,
                    {"mof_batched_conv1d_bf16": skinny_gemm._CONV_ARGTYPES}, flags, tmp_path, monkeypatch)
    assert fp32.mof_kernel_lanes() == lanes and bf16.mof_kernel_lanes() == lanes
    g = torch.Generator().manual_seed(lanes)
    # N, O, K across the blocks' remainders: 4 rows of W, 4 (or 2 × 2) rows of X, K mod 8 / 16 / 32
    for e, n, o, k in [(1, 1, 1, 1), (3, 5, 7, 519), (2, 4, 6, 37), (4, 16, 33, 1024), (2, 13, 5, 700), (1, 2, 3, 7)]:
        x, w, b = torch.randn(e, n, k, generator=g), torch.randn(e, o, k, generator=g), torch.randn(e, o, generator=g)
        y = torch.empty(e, n, o)
        assert fp32.mof_batched_linear(x.data_ptr(), w.data_ptr(), b.data_ptr(), y.data_ptr(), e, n, o, k, 2) == 0
        ref = skinny_gemm.batched_linear_torch(x, w, b)
        assert (y - ref).abs().max() <= 1e-5 * (float(ref.abs().max()) + 1.0)
        wb, bb = w.bfloat16(), b.bfloat16()
        assert bf16.mof_batched_linear_bf16(x.data_ptr(), wb.data_ptr(), bb.data_ptr(), y.data_ptr(), e, n, o, k, 2) == 0
        ref = torch.baddbmm(bb.float()[:, None], x, wb.float().transpose(1, 2))  # exact products of the unrounded X
        assert (y - ref).abs().max() <= 1e-5 * (float(ref.abs().max()) + 1.0)
    # the fused convolution: the same products of the rows it builds (torch's conv1d as reference)
    e, bsz, t, c, kernel, stride, padding, o = 2, 2, 9, 19, 5, 2, 2, 6
    x = torch.randn(e, bsz, t, c, generator=g)
    w, b = torch.randn(e, o, c * kernel, generator=g), torch.randn(e, o, generator=g)
    t_out = (t + 2 * padding - kernel) // stride + 1
    for lib, fn, wt, bt in ((fp32, "mof_batched_conv1d", w, b), (bf16, "mof_batched_conv1d_bf16", w.bfloat16(), b.bfloat16())):
        y = torch.empty(e, bsz, t_out, o)
        assert getattr(lib, fn)(x.data_ptr(), wt.data_ptr(), bt.data_ptr(), y.data_ptr(), e, bsz, t, c, kernel, stride, padding, o, 2) == 0
        for i in range(e):
            ref = torch.nn.functional.conv1d(x[i].transpose(1, 2), wt[i].float().view(o, c, kernel), bt[i].float(),
                                             stride, padding).transpose(1, 2)
            assert (y[i] - ref).abs().max() <= 1e-5 * (float(ref.abs().max()) + 1.0)


@pytest.mark.parametrize(("flags", "lanes"), BUILDS)
def test_the_group_norm_mish_kernel_of_each_branch_equals_torch(flags: tuple[str, ...], lanes: int, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    lib = _library(fused_norm._SOURCE, "mof_group_norm_mish", fused_norm._ARGTYPES, {}, flags, tmp_path, monkeypatch)
    assert lib.mof_kernel_lanes() == lanes
    g = torch.Generator().manual_seed(7)
    # channels per group 1, 5, 8, 32: partial vectors of both widths; z reaching past Mish's cut at 20
    for e, b, t, c, groups in [(1, 1, 7, 2, 2), (3, 2, 5, 40, 8), (2, 1, 16, 64, 8), (4, 1, 4, 256, 8)]:
        x = 3.0 * torch.randn(e, b, t, c, generator=g) + 5.0 * torch.randn(e, 1, 1, c, generator=g)
        w, bias = 1.0 + 8.0 * torch.randn(e * c, generator=g), torch.randn(e * c, generator=g)
        film = torch.randn(e, b, 2 * c, generator=g)
        for params in (torch.float32, torch.bfloat16):
            wp, bp = w.to(params), bias.to(params)
            ref = fused_norm.group_norm_mish_torch(x.double(), groups, wp.double(), bp.double(), 1e-5, film.double(), True)
            y = torch.empty_like(x)
            assert lib.mof_group_norm_mish(x.data_ptr(), y.data_ptr(), wp.data_ptr(), bp.data_ptr(), int(params == torch.bfloat16),
                                           film.data_ptr(), film.stride(0), film.stride(1), 1,
                                           e, b, t, c, groups, 1e-5, 2) == 0
            assert float(ref.abs().max()) > 20.0  # past the cut
            assert bool(((y.double() - ref).abs() <= 1e-5 * (1.0 + ref.abs())).all())
