"""ConditionalUnet1D: Diffusion Policy's structure, names, shapes and conditioning."""

from __future__ import annotations

import math

import pytest
import torch

from mof_core.models.unet1d import ConditionalUnet1D, SinusoidalPosEmb

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def small_unet(**kw: object) -> ConditionalUnet1D:
    args: dict[str, object] = {"input_dim": 20, "global_cond_dim": 12, "diffusion_step_embed_dim": 16,
                               "down_dims": (16, 32, 64), "kernel_size": 5, "n_groups": 8}
    args.update(kw)
    return ConditionalUnet1D(**args)  # type: ignore[arg-type]


def test_shapes_and_diffusion_policy_parameter_names() -> None:
    net = small_unet()
    x = torch.randn(3, 16, 20)
    out = net(x, torch.tensor([0, 5, 9]), torch.randn(3, 12))
    assert out.shape == x.shape
    keys = set(net.state_dict())
    # the key names of diffusion_policy.model.diffusion.conditional_unet1d.ConditionalUnet1D
    for k in ("diffusion_step_encoder.1.weight", "diffusion_step_encoder.3.weight",
              "down_modules.0.0.blocks.0.block.0.weight", "down_modules.0.0.blocks.0.block.1.weight",
              "down_modules.0.0.cond_encoder.1.weight", "down_modules.0.0.residual_conv.weight",
              "down_modules.0.2.conv.weight", "mid_modules.1.blocks.1.block.0.weight",
              "up_modules.0.0.residual_conv.weight", "up_modules.1.2.conv.weight", "final_conv.0.block.0.weight",
              "final_conv.1.weight"):
        assert k in keys, k
    assert "down_modules.2.2.conv.weight" not in keys  # no downsampling after the last level


def test_paper_configuration_parameter_count() -> None:
    # App. C.3: down dims [256, 512, 1024], step embedding 128, kernel 5, 8 groups, FiLM. The
    # count follows from the architecture: convolutions, GroupNorm, FiLM Linears over
    # cond = 128 + G, residual 1x1 convs, the step MLP, the down/up samplers.
    g = 458
    with torch.device("meta"):  # shapes only: no memory, no initialization time
        net = ConditionalUnet1D(20, g, 128, (256, 512, 1024), 5, 8)
    n = sum(p.numel() for p in net.parameters())

    def conv(i: int, o: int, k: int) -> int:
        return i * o * k + o

    def res(i: int, o: int) -> int:
        return conv(i, o, 5) + conv(o, o, 5) + 4 * o + (128 + g) * 2 * o + 2 * o + (conv(i, o, 1) if i != o else 0)

    expected = (128 * 512 + 512 + 512 * 128 + 128
                + res(20, 256) + res(256, 256) + conv(256, 256, 3)
                + res(256, 512) + res(512, 512) + conv(512, 512, 3)
                + res(512, 1024) + res(1024, 1024)
                + 2 * res(1024, 1024)
                + res(2048, 512) + res(512, 512) + conv(512, 512, 4)
                + res(1024, 256) + res(256, 256) + conv(256, 256, 4)
                + conv(256, 256, 5) + 2 * 256 + conv(256, 20, 1))
    assert n == expected
    assert 69e6 < n < 70e6  # the 69.4 M per expert of the issue


def test_film_conditioning_and_step_change_the_output() -> None:
    torch.manual_seed(0)
    net = small_unet().eval()
    x = torch.randn(2, 16, 20)
    c = torch.randn(2, 12)
    base = net(x, 3, c)
    assert not torch.allclose(base, net(x, 3, c + 1.0), atol=1e-4)
    assert not torch.allclose(base, net(x, 7, c), atol=1e-4)
    # per-sample step: sample i only depends on its own step
    mixed = net(x, torch.tensor([3, 7]), c)
    assert torch.allclose(mixed[0], base[0], atol=1e-6)
    assert torch.allclose(mixed[1], net(x, 7, c)[1], atol=1e-6)


def test_every_parameter_gets_a_gradient() -> None:
    net = small_unet()
    net(torch.randn(2, 8, 20), torch.tensor([1, 2]), torch.randn(2, 12)).square().mean().backward()
    dead = [n for n, p in net.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert dead == []


def test_bad_inputs_name_what_is_wrong() -> None:
    net = small_unet()
    with pytest.raises(ValueError, match="multiple of 4"):
        net(torch.randn(1, 10, 20), 0, torch.randn(1, 12))
    with pytest.raises(ValueError, match="global_cond"):
        net(torch.randn(1, 8, 20), 0, torch.randn(1, 11))
    with pytest.raises(ValueError, match="sample"):
        net(torch.randn(1, 8, 19), 0, torch.randn(1, 12))
    with pytest.raises(ValueError, match="timestep"):
        net(torch.randn(2, 8, 20), torch.tensor([1, 2, 3]), torch.randn(2, 12))
    with pytest.raises(ValueError, match="groups"):
        ConditionalUnet1D(20, 4, 16, (12, 24), 5, 8)
    with pytest.raises(ValueError, match="odd"):
        ConditionalUnet1D(20, 4, 16, (16, 32), 4, 8)


def test_sinusoidal_embedding_values() -> None:
    emb = SinusoidalPosEmb(8)(torch.tensor([0.0, 2.0]))
    half = 4
    freqs = torch.exp(-math.log(10000) / (half - 1) * torch.arange(half))
    assert torch.allclose(emb[0], torch.cat([torch.zeros(4), torch.ones(4)]))
    assert torch.allclose(emb[1], torch.cat([torch.sin(2 * freqs), torch.cos(2 * freqs)]), atol=1e-6)
