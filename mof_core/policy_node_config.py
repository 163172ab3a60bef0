"""The parameters of ``policy_node``, in one place (ROS-free, so they are tested without ROS).

`PolicyNodeConfig`'s field defaults are the node's parameter defaults: ``policy_node`` declares
exactly these names with these values, `config/policy.yaml` names every one with the same value
(a test checks both), and the timing fields take their defaults from
`mof_core.policy_runner.RunnerConfig`, the class that uses them, so the three cannot drift.
"""

from __future__ import annotations

import dataclasses
import pathlib
from dataclasses import dataclass
from typing import Any

from mof_core.policy_runner import RunnerConfig

NODE_NAME = "policy_node"
#: What the node can run: a checkpoint, or the scripted demonstrator of a task.
POLICY_KINDS = ("learned", "scripted")
DEFAULT_YAML = pathlib.Path(__file__).resolve().parents[1] / "config" / "policy.yaml"
_RUNNER = RunnerConfig()


@dataclass(frozen=True)
class PolicyNodeConfig:
    """``policy_node``'s parameters (their meaning: the comments in config/policy.yaml)."""

    policy: str = "learned"
    checkpoint: str = ""
    task: str = ""
    horizon: int = 16
    device: str = "cpu"
    dtype: str = _RUNNER.dtype
    replan_period: float = _RUNNER.replan_period
    action_dt: float = _RUNNER.action_dt
    max_obs_age: float = _RUNNER.max_obs_age
    #: 0: half of action_dt (RunnerConfig.obs_tolerance None); a ROS parameter cannot be None.
    obs_tolerance: float = 0.0
    check_period: float = 0.05
    num_threads: int = 2
    model_path: str = ""
    frame_id: str = "base"
    joint_states_topic: str = "/joint_states"
    odom_topic: str = "/odom"
    camera_topic_template: str = "/camera/{camera}/image_raw"
    pointcloud_topic: str = ""
    object_poses_topic: str = "/mof/object_poses"

    def __post_init__(self) -> None:
        if self.policy not in POLICY_KINDS:
            raise ValueError(f"parameter 'policy' must be one of {POLICY_KINDS}, got {self.policy!r}")
        for name in ("horizon", "num_threads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"parameter {name!r} must be an integer >= 1, got {value!r}")
        if not self.check_period > 0:
            raise ValueError(f"parameter 'check_period' must be > 0 s, got {self.check_period!r}")
        if not self.obs_tolerance >= 0:
            raise ValueError(f"parameter 'obs_tolerance' must be >= 0 s (0: half of action_dt), got {self.obs_tolerance!r}")
        self.runner_config()  # validates the timing fields and the dtype

    def to_parameters(self) -> dict[str, Any]:
        """name → value, the parameters the node declares (in declaration order)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def runner_config(self) -> RunnerConfig:
        """The `RunnerConfig` these parameters give."""
        return RunnerConfig(
            action_dt=float(self.action_dt), replan_period=float(self.replan_period),
            max_obs_age=float(self.max_obs_age), obs_tolerance=float(self.obs_tolerance) or None, dtype=str(self.dtype),
        )  # fmt: skip
