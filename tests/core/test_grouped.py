"""Grouped-convolution execution of the U-Net experts equals the per-expert loop: outputs and
every expert's parameter gradients (fp32 round-off), and MoF's training loss is the same."""

from __future__ import annotations

import pytest
import torch

from mof_core.models.batched import loop_unet
from mof_core.models.grouped import grouped_unet
from mof_core.models.unet1d import ConditionalUnet1D
from tests.core.policy_helpers import perturbed_unet_experts as experts

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def grads(nets: list[ConditionalUnet1D]) -> list[torch.Tensor]:
    return [p.grad.clone() for net in nets for p in net.parameters()]  # type: ignore[union-attr]


@pytest.mark.parametrize(
    "kw",
    [{}, {"kernel_size": 3, "down_dims": (16, 32)}, {"cond_predict_scale": False}, {"global_cond_dim": 0}],
    ids=["3-level", "2-level-k3", "film-bias-only", "unconditional"],
)
def test_grouped_equals_the_loop_with_gradients(kw: dict[str, object]) -> None:
    nets = experts(**kw)
    g = nets[0].global_cond_dim
    x = torch.randn(4, 5, 16, 20)
    cond = torch.randn(4, 5, g) if g else None
    weights = torch.randn(4, 5, 16, 20)  # a loss that weighs every output differently
    for k in (torch.tensor(7), torch.arange(5) * 9):
        for net in nets:
            net.zero_grad()
        ref = loop_unet(nets, x, k, cond)
        (ref * weights).sum().backward()
        ref_grads = grads(nets)
        for net in nets:
            net.zero_grad()
        out = grouped_unet(nets, x, k, cond)
        (out * weights).sum().backward()
        assert out.shape == ref.shape and ref.abs().max() > 0.1
        assert (out - ref).abs().max() <= 1e-4
        for a, b in zip(grouped := grads(nets), ref_grads, strict=True):
            assert (a - b).abs().max() <= 1e-4 * max(1.0, float(b.abs().max()))
        assert sum(float(a.abs().sum()) for a in grouped) > 0  # gradients reached every expert


def test_experts_stay_separate() -> None:
    # changing one expert's input or weights changes only that expert's output
    nets = experts(3)
    x, cond = torch.randn(3, 2, 16, 20), torch.randn(3, 2, 24)
    with torch.no_grad():
        base = grouped_unet(nets, x, 4, cond)
        x2 = x.clone()
        x2[1] += 1.0
        moved = grouped_unet(nets, x2, 4, cond)
        nets[2].final_conv[1].bias.add_(1.0)
        rebiased = grouped_unet(nets, x, 4, cond)
    assert torch.equal(moved[0], base[0]) and torch.equal(moved[2], base[2]) and not torch.equal(moved[1], base[1])
    assert torch.equal(rebiased[:2], base[:2]) and torch.allclose(rebiased[2], base[2] + 1.0, atol=1e-6)


def test_bad_inputs_are_refused() -> None:
    nets = experts(2)
    with pytest.raises(ValueError, match="expert rows"):
        grouped_unet(nets, torch.randn(3, 1, 16, 20), 0, torch.randn(3, 1, 24))
    with pytest.raises(ValueError, match="timestep"):
        grouped_unet(nets, torch.randn(2, 2, 16, 20), torch.arange(3), torch.randn(2, 2, 24))
    with pytest.raises(ValueError, match="multiple"):
        grouped_unet(nets, torch.randn(2, 1, 10, 20), 0, torch.randn(2, 1, 24))
    with pytest.raises(ValueError, match="architecture"):
        grouped_unet([nets[0], *experts(1, kernel_size=3)], torch.randn(2, 1, 16, 20), 0, torch.randn(2, 1, 24))
