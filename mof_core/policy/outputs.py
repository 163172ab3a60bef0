"""What a policy returns: `PolicyOutput` (docs/interfaces.md, "Observations given to a policy")."""

from __future__ import annotations

from dataclasses import dataclass

import torch

MODES = ("router", "uniform", "single")


@dataclass
class PolicyOutput:
    """actions (B, horizon, action_dim): canonical action layout, base frame of the newest
    observation step, unnormalized. router_weights (B, denoising steps, n_experts): the weights
    of every step of every sample, rows on the simplex. expert_names: one per weight column."""

    actions: torch.Tensor
    router_weights: torch.Tensor
    expert_names: tuple[str, ...]
    mode: str

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"PolicyOutput.mode must be one of {MODES}, got {self.mode!r}")
        if self.actions.ndim != 3:
            raise ValueError(f"PolicyOutput.actions must be (B, horizon, dim), got {tuple(self.actions.shape)}")
        w = self.router_weights
        if w.ndim != 3 or w.shape[0] != self.actions.shape[0] or w.shape[2] != len(self.expert_names):
            raise ValueError(
                f"PolicyOutput.router_weights must be (B={self.actions.shape[0]}, steps, {len(self.expert_names)}), got {tuple(w.shape)}"
            )

    def late_phase_weights(self, last_steps: int = 4) -> torch.Tensor:
        """(B, n_experts): mean weights over the last `last_steps` denoising steps (App. D)."""
        if last_steps < 1:
            raise ValueError(f"last_steps must be ≥ 1, got {last_steps}")
        return self.router_weights[:, -last_steps:].mean(dim=1)
