"""Stacked-expert execution equals the per-expert loop (fp32, ≤ 1e-4), with and without autograd."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from mof_core.models import batched as batched_module
from mof_core.models import skinny_gemm
from mof_core.models.batched import StackedDiT, StackedUnet1D, _ConvTranspose, _Source, loop_unet
from mof_core.models.dit import DiTDenoiser
from tests.core.policy_helpers import perturbed_unet_experts as experts

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize(("batch", "kernel_size"), [(1, 5), (3, 3)])
def test_stacked_equals_loop(batch: int, kernel_size: int) -> None:
    nets = experts(kernel_size=kernel_size)
    stacked = StackedUnet1D(nets)
    x = torch.randn(4, batch, 16, 20)
    c = torch.randn(4, batch, 24)
    with torch.no_grad():
        for k in (0, 17, torch.arange(batch) * 5 + 1):
            ref = loop_unet(nets, x, k, c)
            out = stacked(x, k, c)
            assert ref.abs().max() > 0.1
            assert (out - ref).abs().max() <= 1e-4


def test_film_table_matches_per_step_film() -> None:
    nets = experts(3)
    stacked = StackedUnet1D(nets)
    c = torch.randn(3, 2, 24)
    steps = torch.tensor([19, 12, 6, 0])
    with torch.no_grad():
        table = stacked.film_table(steps, c)  # (E, S, B, F)
        x = torch.randn(3, 2, 8, 20)
        for i, k in enumerate(steps):
            assert torch.allclose(table[:, i], stacked.film_per_sample(k.expand(2), c), atol=1e-5)
            assert (stacked.forward(x, table[:, i]) - loop_unet(nets, x, k, c)).abs().max() <= 1e-4


def test_cached_weights_follow_parameter_updates() -> None:
    nets = experts(2)
    stacked = StackedUnet1D(nets)
    x, c = torch.randn(2, 1, 8, 20), torch.randn(2, 1, 24)
    with torch.no_grad():
        before = stacked(x, 3, c)
        opt = torch.optim.SGD([p for n in nets for p in n.parameters()], lr=0.5)
    loss = loop_unet(nets, x, 3, c).square().mean()
    loss.backward()
    opt.step()  # in-place update: the stacked cache must notice
    with torch.no_grad():
        after = stacked(x, 3, c)
        assert (after - before).abs().max() > 1e-3
        assert (after - loop_unet(nets, x, 3, c)).abs().max() <= 1e-4
        nets[1].load_state_dict(nets[0].state_dict())
        again = stacked(x, 3, c)
        assert (again - loop_unet(nets, x, 3, c)).abs().max() <= 1e-4


def test_pinned_weights_are_checked_once_and_equal_the_unpinned_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    nets = experts(2)
    stacked = StackedUnet1D(nets)
    x, c = torch.randn(2, 1, 8, 20), torch.randn(2, 1, 24)
    reads = []
    key = stacked._param_key
    monkeypatch.setattr(stacked, "_param_key", lambda: reads.append(1) or key())
    with torch.no_grad():
        free = [stacked(x, k, c) for k in (3, 9)]
        n_free = len(reads)
        reads.clear()
        with stacked.pinned():
            pinned = [stacked(x, k, c) for k in (3, 9)]
        assert len(reads) == 1 < n_free  # one check at entry; each unpinned call checks ~3 times
        assert all(torch.equal(a, b) for a, b in zip(free, pinned))
        # outside the block the check is back: a replaced storage is rebuilt, not served stale
        nets[0].final_conv[1].weight.data = nets[0].final_conv[1].weight.data * 2.0
        assert (stacked(x, 3, c) - loop_unet(nets, x, 3, c)).abs().max() <= 1e-4
        assert (stacked(x, 3, c) - free[0]).abs().max() > 1e-3


def test_cached_weights_follow_replaced_parameters_and_modules() -> None:
    """The cache check reads a stored module list (not the module tree) between registrations:
    a new Parameter object (by ``setattr`` or written into ``_parameters``), a new submodule,
    ``load_state_dict(assign=True)`` and a replaced ``.data`` must each still be seen."""
    nets = experts(2)
    donor = experts(2, seed=1)
    stacked = StackedUnet1D(nets)
    x, c = torch.randn(2, 1, 8, 20), torch.randn(2, 1, 24)

    def follows_loop() -> None:
        out = stacked(x, 3, c)
        assert (out - loop_unet(nets, x, 3, c)).abs().max() <= 1e-4

    with torch.no_grad():
        follows_loop()
        conv = nets[0].final_conv[1]
        conv.weight = nn.Parameter(conv.weight.detach() + 0.5)  # a new Parameter object
        follows_loop()
        nets[1].final_conv[1] = donor[1].final_conv[1]  # a new submodule
        follows_loop()
        nets[0].load_state_dict(donor[0].state_dict(), assign=True)  # new Parameters everywhere
        follows_loop()
        bias = nets[1].final_conv[1].bias
        bias.data = bias.detach() - 1.0  # same Parameter, new storage
        follows_loop()
        # written into the dict, no hook runs (what Module.to does with overwritten parameters)
        norm = nets[0].final_conv[0].block[1]
        norm._parameters["weight"] = nn.Parameter(norm.weight.detach() * 2.0)
        follows_loop()


def test_gradients_equal_the_loop_gradients() -> None:
    nets = experts(3)
    stacked = StackedUnet1D(nets)
    x, c = torch.randn(3, 2, 8, 20), torch.randn(3, 2, 24, requires_grad=True)
    k = torch.tensor([4, 11])
    target = torch.randn(3, 2, 8, 20)
    ((loop_unet(nets, x, k, c) - target) ** 2).mean().backward()
    ref = [p.grad.clone() for n in nets for p in n.parameters()]  # type: ignore[union-attr]
    ref_c = c.grad.clone()  # type: ignore[union-attr]
    for n in nets:
        n.zero_grad()
    c.grad = None
    ((stacked(x, k, c) - target) ** 2).mean().backward()
    got = [p.grad for n in nets for p in n.parameters()]
    assert all(g is not None for g in got)
    assert max(float((a - b).abs().max()) for a, b in zip(ref, got)) <= 1e-4  # type: ignore[operator]
    assert (ref_c - c.grad).abs().max() <= 1e-5  # type: ignore[operator]


def test_conv_transpose_overlap_add_equals_torch() -> None:
    torch.manual_seed(1)
    convs = [nn.ConvTranspose1d(8, 6, 4, 2, 1) for _ in range(2)]
    x = torch.randn(2, 3, 5, 8)  # (E, B, T, C)
    with torch.no_grad():
        out = _ConvTranspose(convs, _Source(alias=True))(x)
        for e in range(2):
            ref = convs[e](x[e].transpose(1, 2)).transpose(1, 2)
            assert (out[e] - ref).abs().max() <= 1e-5


@pytest.mark.parametrize("shape", [(1, 1, 1, 1), (3, 5, 7, 519), (2, 4, 1027, 515), (4, 16, 33, 1024), (2, 13, 5, 700), (2, 60, 8, 16)])
def test_batched_linear_kernel_equals_torch(shape: tuple[int, int, int, int], monkeypatch: pytest.MonkeyPatch) -> None:
    e, n, o, k = shape
    # every shape through the kernel (row / column / K remainders), not only those it is picked for
    monkeypatch.setattr(skinny_gemm, "MIN_REDUCTION", 1)
    monkeypatch.setattr(skinny_gemm, "MAX_ROWS", 64)
    g = torch.Generator().manual_seed(0)
    x, w, b = torch.randn(e, n, k, generator=g), torch.randn(e, o, k, generator=g), torch.randn(e, o, generator=g)
    with torch.no_grad():
        ref = skinny_gemm.batched_linear_torch(x, w, b)
        out = skinny_gemm.batched_linear(x, w, b)
        assert out.shape == (e, n, o)
        scale = float(ref.abs().max()) + 1.0
        assert (out - ref).abs().max() <= 1e-5 * scale
        assert (skinny_gemm.batched_linear(x, w, None) - skinny_gemm.batched_linear_torch(x, w, None)).abs().max() <= 1e-5 * scale
    with pytest.raises(ValueError, match="do not fit"):
        skinny_gemm.batched_linear(x, w[:, :, :-1] if k > 1 else torch.randn(e, o, 2), b)


@pytest.mark.parametrize("shape", [(1, 1, 1, 1), (3, 5, 7, 519), (2, 4, 1027, 515), (4, 16, 33, 1024), (2, 13, 5, 700), (2, 6, 8, 33)])
def test_batched_linear_bf16_kernel_equals_torch(shape: tuple[int, int, int, int], monkeypatch: pytest.MonkeyPatch) -> None:
    # bf16 weights: the kernel multiplies them by the fp32 X exactly and accumulates in fp32; the
    # torch fallback rounds X to bf16 first (a bf16 matmul)
    available, why = skinny_gemm.kernel_available_bf16()
    if not available:
        pytest.skip(why)  # no kernel here: the torch path rounds X, which this test would reject
    e, n, o, k = shape
    monkeypatch.setattr(skinny_gemm, "MIN_REDUCTION", 1)
    monkeypatch.setattr(skinny_gemm, "MAX_ROWS_BF16", 64)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(e, n, k, generator=g)
    w, b = torch.randn(e, o, k, generator=g).bfloat16(), torch.randn(e, o, generator=g).bfloat16()
    with torch.no_grad():
        ref = torch.baddbmm(b.float()[:, None], x, w.float().transpose(1, 2))  # exact products of fp32 X
        for bias in (b, None):
            out = skinny_gemm.batched_linear(x, w, bias)
            assert out.dtype == torch.float32 and out.shape == (e, n, o)
            want = ref if bias is not None else ref - b.float()[:, None]
            assert (out - want).abs().max() <= 1e-5 * (float(want.abs().max()) + 1.0)
        # and the fallback (torch) path agrees with the kernel to bf16 output rounding
        fallback = skinny_gemm.batched_linear_bf16_torch(x, w, b)
        assert (fallback - ref).abs().max() <= 1e-2 * (float(ref.abs().max()) + 1.0)


def test_stacked_bf16_is_close_to_the_fp32_loop_and_stores_bf16() -> None:
    nets = experts()
    stacked = StackedUnet1D(nets)
    x, c = torch.randn(4, 2, 16, 20), torch.randn(4, 2, 24)
    with torch.no_grad():
        ref = loop_unet(nets, x, 7, c)
        stacked.bind(torch.bfloat16)
        assert all(p.dtype == torch.bfloat16 for n in nets for p in n.parameters())
        assert stacked.stacked_bytes() == sum(p.numel() * 2 for n in nets for p in n.parameters())
        out = stacked(x, 7, c)
        assert out.dtype == torch.float32
        rel = float((out - ref).abs().max() / ref.abs().max())
        assert 0 < rel <= 0.03
        assert float((loop_unet(nets, x, 7, c) - ref).abs().max() / ref.abs().max()) <= 0.03  # autocast loop


def test_stacked_dit_shares_the_experts_storage() -> None:
    torch.manual_seed(0)
    nets = [DiTDenoiser(23, 10, horizon=8, d_model=32, n_layers=2, n_heads=4) for _ in range(3)]
    stacked = StackedDiT(nets)
    with torch.no_grad():
        stacked(torch.randn(3, 1, 8, 23), 4, torch.randn(3, 1, 10))
    storages = {t.untyped_storage().data_ptr() for t in stacked._stacked}
    assert all(p.untyped_storage().data_ptr() in storages for n in nets for p in n.parameters())
    assert stacked.stacked_bytes() == sum(p.numel() * 4 for n in nets for p in n.parameters())


def test_kernel_is_built_on_this_machine() -> None:
    # the CI machines have a C compiler and AVX-512 or AVX2 (an AMD Zen 3 has no AVX-512): the
    # fast path must actually run there, in the branch of its instruction set
    level = skinny_gemm.simd_level()
    if level is None:
        pytest.skip("neither AVX-512F nor AVX2 with FMA on this CPU: the torch path is used")
    for available, why in (skinny_gemm.kernel_available(), skinny_gemm.kernel_available_bf16()):
        assert available, why
        assert why.startswith(level + " ")


def test_experts_must_share_an_architecture() -> None:
    a = experts(1)[0]
    b = experts(1, down_dims=(16, 32, 128))[0]
    with pytest.raises(ValueError, match="same architecture"):
        StackedUnet1D([a, b])
    with pytest.raises(ValueError, match="global_cond"):
        StackedUnet1D([a, a])(torch.randn(2, 1, 8, 20), 0, torch.randn(2, 1, 23))


def test_policy_benchmark_command_reports_both_paths(capsys: pytest.CaptureFixture[str]) -> None:
    # the benchmark's figures are not asserted (benchmarks are not tests); its report must be
    # complete and its two MoF paths must agree
    import json

    from mof_core.cli import main

    assert main(["bench", "policy", "--config", "tiny", "--repeats", "1", "--warmup", "0", "--threads", "1", "--no-memory", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    tiny = report["configs"]["tiny"]
    for path in ("naive_loop", "batched", "dp_single"):
        assert set(tiny[path]) >= {"median_ms", "p90_ms"} and tiny[path]["median_ms"] > 0
    assert tiny["max_abs_diff_actions"] <= 1e-4 and tiny["parameters"]["per_expert"] > 0
    assert tiny["experts"] == ["base_rel", "left", "right", "rel_traj"] and "ratio_batched_over_naive" in tiny


def test_stacked_dit_equals_loop_with_and_without_autograd() -> None:
    torch.manual_seed(0)
    nets = [DiTDenoiser(23, 10, horizon=8, d_model=32, n_layers=2, n_heads=4) for _ in range(3)]
    with torch.no_grad():
        for n in nets:
            for p in n.parameters():
                p.add_(torch.randn_like(p) * 0.1)
    stacked = StackedDiT(nets)
    x, c = torch.randn(3, 2, 8, 23), torch.randn(3, 2, 10)
    steps = torch.tensor([30, 12, 0])
    with torch.no_grad():
        table = stacked.film_table(steps, c)
        for i, k in enumerate(steps):
            ref = loop_unet(nets, x, k, c)
            assert ref.abs().max() > 0.1
            assert (stacked.forward(x, table[:, i]) - ref).abs().max() <= 1e-4
        assert (stacked(x, torch.tensor([3, 40]), c) - loop_unet(nets, x, torch.tensor([3, 40]), c)).abs().max() <= 1e-4
    out = stacked(x, torch.tensor([3, 40]), c)
    out.square().mean().backward()
    assert all(n.blocks[1].mlp[2].weight.grad is not None and n.blocks[1].mlp[2].weight.grad.abs().sum() > 0 for n in nets)


@pytest.mark.parametrize(("e", "b", "t", "c", "kernel", "stride", "padding"),
                         [(4, 1, 16, 256, 5, 1, 2), (3, 2, 8, 19, 5, 1, 2), (2, 1, 16, 40, 3, 2, 1), (1, 3, 7, 33, 3, 2, 1),
                          (2, 1, 4, 70, 5, 1, 2), (2, 2, 5, 16, 3, 1, 0), (1, 1, 1, 64, 5, 1, 2)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_conv_kernels_build_the_im2col_rows_themselves(e: int, b: int, t: int, c: int, kernel: int, stride: int, padding: int,
                                                      dtype: torch.dtype, monkeypatch: pytest.MonkeyPatch) -> None:
    # the fused kernels read x unpadded and build each row (bf16: in its permuted order): the same
    # products as the linear kernels on torch's im2col rows, bit for bit, and the convolution itself
    for available, why in (skinny_gemm.kernel_available(), skinny_gemm.kernel_available_bf16()):
        if not available:
            pytest.skip(why)
    _every_shape_through_the_kernels(monkeypatch)
    g = torch.Generator().manual_seed(e * 100 + c)
    x = torch.randn(e, b, t, c, generator=g)
    w = torch.randn(e, 7, c * kernel, generator=g).to(dtype)
    bias = torch.randn(e, 7, generator=g).to(dtype)
    with torch.no_grad():
        for bb in (bias, None):
            fused = skinny_gemm.batched_conv1d(x, w, bb, kernel, stride, padding)
            t_out = (t + 2 * padding - kernel) // stride + 1
            rows = skinny_gemm.im2col(x, kernel, stride, padding)
            assert fused.shape == (e, b, t_out, 7)
            assert torch.equal(fused.reshape(e, b * t_out, 7), skinny_gemm.batched_linear(rows, w, bb))
            for i in range(e):  # and it is the convolution: torch's Conv1d with the (bf16) weights in fp32
                ref = torch.nn.functional.conv1d(x[i].transpose(1, 2), w[i].float().view(7, c, kernel),
                                                 None if bb is None else bb[i].float(), stride, padding).transpose(1, 2)
                assert (fused[i] - ref).abs().max() <= 1e-5 * (float(ref.abs().max()) + 1.0)
    with pytest.raises(ValueError, match="do not fit"):
        skinny_gemm.batched_conv1d(x, w[:, :, :-1], bias, kernel, stride, padding)


def _every_shape_through_the_kernels(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(skinny_gemm, "bf16_kernel_limits", lambda: (64, 1))  # on any CPU
    monkeypatch.setattr(skinny_gemm, "MAX_ROWS", 64)
    monkeypatch.setattr(skinny_gemm, "MIN_REDUCTION", 1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_stacked_unet_is_unchanged_by_the_fused_convolution(dtype: torch.dtype, monkeypatch: pytest.MonkeyPatch) -> None:
    # the fused im2col changes where the rows are built, not one bit of the stacked U-Net's output
    for available, why in (skinny_gemm.kernel_available(), skinny_gemm.kernel_available_bf16()):
        if not available:
            pytest.skip(why)
    _every_shape_through_the_kernels(monkeypatch)
    nets = experts()
    stacked = StackedUnet1D(nets)
    x, c = torch.randn(4, 1, 16, 20), torch.randn(4, 1, 24)
    torch_rows = skinny_gemm.im2col
    built_by_torch: list[tuple[int, int, int]] = []

    def counted(x: torch.Tensor, kernel: int, stride: int, padding: int) -> torch.Tensor:
        built_by_torch.append((kernel, stride, padding))
        return torch_rows(x, kernel, stride, padding)

    def unfused(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None, kernel: int, stride: int, padding: int) -> torch.Tensor:
        return skinny_gemm.batched_linear(torch_rows(x, kernel, stride, padding), w, b).view(x.shape[0], x.shape[1], -1, w.shape[1])

    with torch.no_grad():
        stacked.bind(dtype)
        monkeypatch.setattr(skinny_gemm, "im2col", counted)
        fused = stacked(x, 7, c)
        # every convolution but the 1×1 ones (whose rows are x itself, a view) built its rows in the kernel
        assert set(built_by_torch) == {(1, 1, 0)}
        monkeypatch.setattr(batched_module, "batched_conv1d", unfused)
        reference = stacked(x, 7, c)
    assert torch.equal(fused, reference)
