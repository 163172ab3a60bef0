"""Settings of the diffusion process (`mof_core.diffusion`), torch-free.

The diffusion layer owns its configuration: `mof_core.diffusion` builds the scheduler from it, and
`mof_core.policy.config.PolicyConfig.scheduler` holds one (re-exported there as
``mof_core.policy.config.SchedulerConfig``). It lives apart from `mof_core.diffusion` so that a
config can be read without importing torch and diffusers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, get_args

BetaSchedule = Literal["squaredcos_cap_v2", "linear", "scaled_linear"]
BETA_SCHEDULES: tuple[BetaSchedule, ...] = get_args(BetaSchedule)


def _positive_int(name: str, v: Any) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return v


@dataclass
class SchedulerConfig:
    """diffusers DDIMScheduler settings."""

    num_train_timesteps: int = 50
    num_inference_steps: int = 16
    beta_schedule: BetaSchedule = "squaredcos_cap_v2"
    #: MoF fuses noise predictions: epsilon is the only choice
    prediction_type: Literal["epsilon"] = "epsilon"
    clip_sample: bool = True

    def __post_init__(self) -> None:
        _positive_int("scheduler.num_train_timesteps", self.num_train_timesteps)
        _positive_int("scheduler.num_inference_steps", self.num_inference_steps)
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError(
                f"scheduler.num_inference_steps ({self.num_inference_steps}) exceeds num_train_timesteps "
                f"({self.num_train_timesteps})"
            )
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"scheduler.beta_schedule must be one of {BETA_SCHEDULES}, got {self.beta_schedule!r}")
        if self.prediction_type != "epsilon":
            raise ValueError(f"scheduler.prediction_type must be 'epsilon' (MoF fuses noise predictions), got {self.prediction_type!r}")
