"""MoF policies and baselines: `build_policy(config)`, `PolicyConfig`, presets.

A trained policy is loaded with `mof_core.train.checkpoint.load_policy` (the training package
depends on this one, never the other way round).

    policy = build_policy(preset("small"))
    policy.set_normalizer(normalizer)
    losses = policy.compute_loss(batch)        # {loss, loss_mix, loss_aux}
    out = policy.predict_action(obs)           # PolicyOutput
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from mof_core.policy.config import (
    PRESETS,
    VARIANTS,
    CameraConfig,
    DiTConfig,
    PointCloudConfig,
    PolicyConfig,
    SchedulerConfig,
    UnetConfig,
    VisionConfig,
    preset,
    with_variant,
)
from mof_core.policy.outputs import PolicyOutput

if TYPE_CHECKING:  # the torch modules are imported on first use, not with the configs
    from mof_core.policy.mof import MoFPolicy


def build_policy(config: PolicyConfig | dict[str, Any], expert_device: str | None = None) -> MoFPolicy:
    """The policy a config describes (MoF, single-frame DP, same-frame ensemble, or MoE-DP);
    `expert_device` ``"meta"`` builds the frame experts without storage (see `MoFPolicy`)."""
    from mof_core.policy.baselines import MoEDPPolicy
    from mof_core.policy.mof import MoFPolicy

    if isinstance(config, dict):
        config = PolicyConfig.from_dict(config)
    if not isinstance(config, PolicyConfig):
        raise ValueError(f"build_policy needs a PolicyConfig or its dict, got {type(config).__name__}")
    return MoEDPPolicy(config, expert_device) if config.method == "moe_dp" else MoFPolicy(config, expert_device)


__all__ = [
    "PRESETS", "VARIANTS", "CameraConfig", "DiTConfig", "PointCloudConfig", "PolicyConfig", "PolicyOutput",
    "SchedulerConfig", "UnetConfig", "VisionConfig", "build_policy", "preset", "with_variant",
]
