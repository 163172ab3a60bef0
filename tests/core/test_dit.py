"""DiT denoiser: adaLN-Zero start, token-permutation equivariance of the attention, conditioning."""

from __future__ import annotations

import pytest
import torch

from mof_core.models.dit import DiTDenoiser

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def dit(**kw: object) -> DiTDenoiser:
    args: dict[str, object] = {"input_dim": 23, "global_cond_dim": 10, "horizon": 8, "d_model": 32, "n_layers": 2, "n_heads": 4}
    args.update(kw)
    torch.manual_seed(0)
    return DiTDenoiser(**args)  # type: ignore[arg-type]


def perturb_(net: DiTDenoiser) -> DiTDenoiser:
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    return net


def test_adaln_zero_starts_at_zero_prediction() -> None:
    net = dit()
    out = net(torch.randn(3, 8, 23), torch.tensor([1, 2, 3]), torch.randn(3, 10))
    assert out.shape == (3, 8, 23)
    assert torch.equal(out, torch.zeros_like(out))


def test_without_positions_the_network_is_permutation_equivariant_over_time() -> None:
    net = perturb_(dit())
    with torch.no_grad():
        net.pos_emb.zero_()
    x, c = torch.randn(2, 8, 23), torch.randn(2, 10)
    perm = torch.randperm(8)
    with torch.no_grad():
        assert torch.allclose(net(x[:, perm], 4, c), net(x, 4, c)[:, perm], atol=1e-5)


def test_prediction_depends_on_step_and_conditioning() -> None:
    net = perturb_(dit()).eval()
    x, c = torch.randn(2, 8, 23), torch.randn(2, 10)
    with torch.no_grad():
        base = net(x, 4, c)
        assert (base - net(x, 40, c)).abs().max() > 1e-3
        assert (base - net(x, 4, c + 1)).abs().max() > 1e-3
        # attention mixes time steps: changing one action step changes the others' predictions
        x2 = x.clone()
        x2[:, 0] += 1.0
        assert (net(x2, 4, c)[:, 1:] - base[:, 1:]).abs().max() > 1e-4


def test_bad_inputs() -> None:
    net = dit()
    with pytest.raises(ValueError, match="sample"):
        net(torch.randn(1, 9, 23), 0, torch.randn(1, 10))
    with pytest.raises(ValueError, match="global_cond"):
        net(torch.randn(1, 8, 23), 0, None)
    with pytest.raises(ValueError, match="divisible"):
        dit(d_model=30, n_heads=4)
