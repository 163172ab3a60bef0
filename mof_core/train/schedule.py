"""Learning-rate schedule: linear warmup, then cosine decay (Diffusion Policy / diffusers).

For step s (optimizer steps, counted from 0), warmup W and total S::

    m(s) = s / W                                          for s < W
    m(s) = max(0, ½ (1 + cos(π · (s − W) / (S − W))))     for W ≤ s ≤ S
    m(s) = 0                                              for s > S

and the learning rate is ``lr · m(s)``. This is `diffusers.optimization.get_cosine_schedule_with_warmup`
with ``num_cycles = ½``; we write it out so that its state is one integer (the step), which
a checkpoint stores without pickle.
"""

from __future__ import annotations

import math

import torch


def cosine_with_warmup(step: int, warmup_steps: int, total_steps: int) -> float:
    """The learning-rate multiplier m(step) in [0, 1] (see the module docstring)."""
    if warmup_steps < 0:
        raise ValueError(f"warmup_steps must be >= 0, got {warmup_steps}")
    if total_steps <= 0:
        raise ValueError(f"total_steps must be > 0, got {total_steps}")
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    if step < warmup_steps:
        return step / warmup_steps
    if step >= total_steps:
        return 0.0
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return max(0.0, 0.5 * (1.0 + math.cos(math.pi * progress)))


class CosineWarmupSchedule:
    """Sets ``lr = base_lr · m(step)`` on every param group of an optimizer.

    ``step`` is the number of optimizer steps taken so far; call :meth:`apply` before each
    optimizer step and :meth:`advance` after it. ``state_dict`` is ``{"step": int}``.
    """

    def __init__(self, optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int) -> None:
        cosine_with_warmup(0, warmup_steps, total_steps)  # validates the arguments
        self.optimizer = optimizer
        self.warmup_steps = int(warmup_steps)
        self.total_steps = int(total_steps)
        self.base_lrs = [float(g.get("initial_lr", g["lr"])) for g in optimizer.param_groups]
        for g, lr in zip(optimizer.param_groups, self.base_lrs):
            g["initial_lr"] = lr
        self.step = 0
        self.apply()

    def multiplier(self) -> float:
        return cosine_with_warmup(self.step, self.warmup_steps, self.total_steps)

    def apply(self) -> None:
        m = self.multiplier()
        for g, lr in zip(self.optimizer.param_groups, self.base_lrs):
            g["lr"] = lr * m

    def advance(self) -> None:
        self.step += 1
        self.apply()

    def last_lr(self) -> list[float]:
        return [float(g["lr"]) for g in self.optimizer.param_groups]

    def state_dict(self) -> dict[str, int]:
        return {"step": self.step}

    def load_state_dict(self, state: dict[str, int]) -> None:
        step = int(state["step"])
        if step < 0:
            raise ValueError(f"schedule step must be >= 0, got {step}")
        self.step = step
        self.apply()
