"""Cosine-with-warmup schedule and EMA: the formulas, against diffusers and by their properties."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from mof_core.train.ema import EMA, ema_decay
from mof_core.train.schedule import CosineWarmupSchedule, cosine_with_warmup


def test_schedule_matches_diffusers() -> None:
    from diffusers.optimization import get_cosine_schedule_with_warmup

    p = nn.Parameter(torch.zeros(1))
    opt_a = torch.optim.AdamW([p], lr=1e-3)
    ref = get_cosine_schedule_with_warmup(opt_a, num_warmup_steps=7, num_training_steps=40)
    opt_b = torch.optim.AdamW([nn.Parameter(torch.zeros(1))], lr=1e-3)
    ours = CosineWarmupSchedule(opt_b, warmup_steps=7, total_steps=40)
    for _ in range(40):
        assert math.isclose(opt_a.param_groups[0]["lr"], opt_b.param_groups[0]["lr"], rel_tol=1e-9, abs_tol=1e-15)
        opt_a.step()
        ref.step()
        ours.advance()


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 50), st.integers(1, 300))
def test_schedule_shape(warmup: int, extra: int) -> None:
    total = warmup + extra
    values = [cosine_with_warmup(s, warmup, total) for s in range(total + 2)]
    assert all(0.0 <= v <= 1.0 for v in values)
    assert values[0] == (0.0 if warmup else 1.0)
    # rises during warmup, peaks at 1 when warmup ends, then never increases
    assert all(a < b for a, b in itertools.pairwise(values[:warmup + 1]))
    assert values[warmup] == 1.0
    assert all(a >= b - 1e-15 for a, b in itertools.pairwise(values[warmup:]))
    assert values[total] == 0.0


def test_schedule_state_round_trip_and_refusals() -> None:
    opt = torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=0.5)
    s = CosineWarmupSchedule(opt, 3, 10)
    for _ in range(5):
        s.advance()
    opt2 = torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=0.5)
    s2 = CosineWarmupSchedule(opt2, 3, 10)
    s2.load_state_dict(s.state_dict())
    assert s2.last_lr() == s.last_lr() and s2.step == 5
    with pytest.raises(ValueError, match="total_steps"):
        CosineWarmupSchedule(opt, 3, 0)
    with pytest.raises(ValueError, match="warmup_steps"):
        cosine_with_warmup(0, -1, 10)


def test_ema_decay_formula() -> None:
    assert ema_decay(0) == 0.0  # the first update copies the weights
    assert math.isclose(ema_decay(9), 1 - 10 ** -0.75)
    values = [ema_decay(n) for n in range(0, 10_000, 97)]
    assert all(a <= b for a, b in itertools.pairwise(values))
    assert ema_decay(10**9) == 0.9999  # clamped at max_decay


def test_ema_update_is_the_weighted_average() -> None:
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4))
    ema = EMA(model)
    shadow = {k: v.clone() for k, v in ema.state_dict().items()}
    for n in range(5):
        with torch.no_grad():
            for p in model.parameters():
                p.add_(torch.randn_like(p))
            model[1].running_mean.add_(1.0)
        d = ema_decay(n)
        ema.update(model)
        for name, value in model.state_dict().items():
            if name in dict(model.named_parameters()):
                shadow[name] = d * shadow[name] + (1 - d) * value
            else:  # buffers are copied
                shadow[name] = value.clone()
            torch.testing.assert_close(ema.state_dict()[name], shadow[name], rtol=1e-6, atol=1e-6)


def test_ema_of_constant_weights_converges_and_copy_to() -> None:
    model = nn.Linear(2, 2)
    ema = EMA(model)
    with torch.no_grad():
        model.weight.fill_(3.0)
    for _ in range(2000):
        ema.update(model)
    torch.testing.assert_close(ema.state_dict()["weight"], torch.full((2, 2), 3.0), atol=1e-3, rtol=0)
    other = nn.Linear(2, 2)
    ema.copy_to(other)
    torch.testing.assert_close(other.weight, ema.state_dict()["weight"])
    with pytest.raises(ValueError, match="shape"):
        ema.load_state_dict({"weight": torch.zeros(3, 2), "bias": torch.zeros(2)}, step=1)
    with pytest.raises(ValueError, match="missing"):
        ema.load_state_dict({"weight": torch.zeros(2, 2)}, step=1)
