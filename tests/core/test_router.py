"""FrameRouter: simplex outputs, uniform start, learnable, checked inputs."""

from __future__ import annotations

import pytest
import torch

from mof_core.models.router import FrameRouter, uniform_weights

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_untrained_router_is_exactly_uniform_and_rows_are_on_the_simplex() -> None:
    torch.manual_seed(0)
    r = FrameRouter(cond_dim=12, n_experts=4, hidden_dim=32)
    w = r(torch.randn(5, 12), torch.tensor([0, 3, 9, 20, 49]))
    assert w.shape == (5, 4)
    assert torch.equal(w, torch.full((5, 4), 0.25))
    with torch.no_grad():
        r.head.weight.normal_()
    w = r(torch.randn(5, 12), 7)
    assert (w >= 0).all() and torch.allclose(w.sum(-1), torch.ones(5), atol=1e-6)
    assert w.std() > 1e-3


def test_router_learns_a_step_and_state_dependent_preference() -> None:
    # target: expert 0 for k < 25, expert 2 otherwise: needs both the step embedding and learning
    torch.manual_seed(0)
    r = FrameRouter(cond_dim=4, n_experts=3, hidden_dim=32, step_embed_dim=16)
    opt = torch.optim.Adam(r.parameters(), lr=1e-2)
    for _ in range(120):
        k = torch.randint(0, 50, (64,))
        target = torch.where(k < 25, 0, 2)
        loss = torch.nn.functional.nll_loss(torch.log(r(torch.randn(64, 4), k)), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        early = r(torch.randn(32, 4), 5).mean(0)
        late = r(torch.randn(32, 4), 45).mean(0)
    assert early[0] > 0.8 and late[2] > 0.8


def test_uniform_weights_and_bad_input() -> None:
    like = torch.zeros(1, dtype=torch.float64)
    w = uniform_weights(3, 4, like)
    assert w.dtype == torch.float64 and torch.equal(w, torch.full((3, 4), 0.25, dtype=torch.float64))
    r = FrameRouter(cond_dim=12, n_experts=4, hidden_dim=8)
    with pytest.raises(ValueError, match="router conditioning"):
        r(torch.randn(2, 11), 0)
    with pytest.raises(ValueError, match="FrameRouter"):
        FrameRouter(cond_dim=12, n_experts=0)
