"""Exponential moving average of model weights (Diffusion Policy's EMAModel).

At its n-th update (n = 0, 1, …, one per optimizer step) every trainable floating-point
parameter θ updates its shadow θ̄::

    d(n) = clip(1 − (1 + n / γ)^(−p), min_decay, max_decay)
    θ̄ ← d(n) · θ̄ + (1 − d(n)) · θ

with the warmup form of the decay (γ = ``inv_gamma`` = 1, p = ``power`` = 0.75 as in Diffusion
Policy), so early shadows follow the weights closely and later ones average over ~1/(1 − d)
steps. Buffers (e.g. GroupNorm has none, BatchNorm running stats) and non-float tensors are
copied, not averaged. The shadow is a plain ``{name: tensor}`` dict, saved with safetensors.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TypeAlias

import torch
from torch import nn


def ema_decay(step: int, power: float = 0.75, inv_gamma: float = 1.0, min_decay: float = 0.0, max_decay: float = 0.9999) -> float:
    """d(step) of the module docstring (d(0) = 0: the first update copies the weights)."""
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    value = 1.0 - (1.0 + step / inv_gamma) ** (-power)
    return float(min(max(value, min_decay), max_decay))


#: (shadows, live tensors) of the averaged state-dict entries, two aligned lists (`torch._foreach_lerp_`).
_AveragedPairs: TypeAlias = tuple[list[torch.Tensor], list[torch.Tensor]]
#: (shadow, live tensor) of each copied entry (buffers, non-float or frozen tensors).
_CopiedPairs: TypeAlias = list[tuple[torch.Tensor, torch.Tensor]]


class EMA:
    """Shadow weights of ``model`` (a copy made at construction, updated by :meth:`update`)."""

    def __init__(
        self,
        model: nn.Module,
        power: float = 0.75,
        inv_gamma: float = 1.0,
        min_decay: float = 0.0,
        max_decay: float = 0.9999,
    ) -> None:
        if not 0.0 <= min_decay <= max_decay < 1.0:
            raise ValueError(f"need 0 <= min_decay <= max_decay < 1, got {min_decay}, {max_decay}")
        if power <= 0 or inv_gamma <= 0:
            raise ValueError(f"power and inv_gamma must be > 0, got {power}, {inv_gamma}")
        self.power = power
        self.inv_gamma = inv_gamma
        self.min_decay = min_decay
        self.max_decay = max_decay
        self.step = 0
        self.shadow: dict[str, torch.Tensor] = {k: v.detach().clone() for k, v in model.state_dict().items()}
        #: (model, its averaged pairs, its copied pairs) of the last `_pairs` call (see there).
        self._cache: tuple[nn.Module, _AveragedPairs, _CopiedPairs] | None = None

    def decay(self) -> float:
        return ema_decay(self.step, self.power, self.inv_gamma, self.min_decay, self.max_decay)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """One EMA step after one optimizer step (see the module docstring)."""
        d = self.decay()
        self.step += 1
        averaged, copied = self._pairs(model)
        if averaged[0]:
            # one fused kernel per list instead of two per tensor: shadow ← d·shadow + (1 − d)·value
            torch._foreach_lerp_(averaged[0], averaged[1], 1.0 - d)
        for shadow, value in copied:
            shadow.copy_(value)

    def _pairs(self, model: nn.Module) -> tuple[_AveragedPairs, _CopiedPairs]:
        """(shadows, live tensors) of the averaged entries and (shadow, live) of the copied ones.

        Built once per model: ``state_dict()`` values share storage with the parameters and
        buffers, which the optimizer updates in place, so the references stay current (building
        the state dict every step cost ~10 ms of a 0.2 s CPU step)."""
        cache = self._cache
        if cache is not None and cache[0] is model:
            return cache[1], cache[2]
        trainable = {name for name, p in model.named_parameters() if p.requires_grad}
        shadows: list[torch.Tensor] = []
        values: list[torch.Tensor] = []
        copied: list[tuple[torch.Tensor, torch.Tensor]] = []
        for name, value in model.state_dict(keep_vars=False).items():
            shadow = self.shadow[name]
            if name in trainable and value.is_floating_point():
                shadows.append(shadow)
                values.append(value)
            else:
                copied.append((shadow, value))
        self._cache = (model, (shadows, values), copied)
        return (shadows, values), copied

    def copy_to(self, model: nn.Module) -> None:
        """Load the shadow weights into ``model``."""
        model.load_state_dict(self.shadow)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.shadow

    def load_state_dict(self, shadow: dict[str, torch.Tensor], step: int) -> None:
        missing = set(self.shadow) - set(shadow)
        extra = set(shadow) - set(self.shadow)
        if missing or extra:
            raise ValueError(f"EMA state does not match the model: missing {sorted(missing)}, unexpected {sorted(extra)}")
        for name, value in shadow.items():
            if value.shape != self.shadow[name].shape:
                raise ValueError(f"EMA tensor {name!r} has shape {tuple(value.shape)}, the model has {tuple(self.shadow[name].shape)}")
            self.shadow[name].copy_(value)
        self.step = int(step)


def parameters_equal(a: Iterable[torch.Tensor], b: Iterable[torch.Tensor]) -> bool:
    """Whether two parameter sequences are bitwise equal (used by the DDP test)."""
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
