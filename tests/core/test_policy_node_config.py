"""policy_node's parameters: one set of defaults (PolicyNodeConfig), which config/policy.yaml
repeats value for value and type for type, and which agree with the runner's own defaults."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from mof_core.policy_node_config import DEFAULT_YAML, NODE_NAME, PolicyNodeConfig
from mof_core.policy_runner import RunnerConfig


def test_yaml_names_every_parameter_with_the_default_value() -> None:
    params = yaml.safe_load(DEFAULT_YAML.read_text())[NODE_NAME]["ros__parameters"]
    defaults = PolicyNodeConfig().to_parameters()
    assert set(params) == set(defaults)
    for name, value in params.items():
        assert value == defaults[name], name
        # ROS refuses a value of another type than the declared parameter's (an int for a double)
        assert type(value) is type(defaults[name]), name
    assert PolicyNodeConfig(**params) == PolicyNodeConfig()


def test_timing_defaults_are_the_runners() -> None:
    assert PolicyNodeConfig().runner_config() == RunnerConfig()
    node = PolicyNodeConfig(replan_period=0.8, obs_tolerance=0.05, dtype="bf16")
    runner = node.runner_config()
    assert (runner.replan_period, runner.obs_tolerance, runner.dtype) == (0.8, 0.05, "bf16")
    assert PolicyNodeConfig().runner_config().obs_tolerance is None  # 0: half of action_dt


def test_parameters_are_declared_in_field_order() -> None:
    assert list(PolicyNodeConfig().to_parameters()) == [f.name for f in dataclasses.fields(PolicyNodeConfig)]


@pytest.mark.parametrize(
    ("change", "match"),
    [({"policy": "random"}, "policy"), ({"horizon": 0}, "horizon"), ({"num_threads": 1.5}, "num_threads"),
     ({"check_period": 0.0}, "check_period"), ({"obs_tolerance": -0.1}, "obs_tolerance"), ({"dtype": "fp16"}, "dtype"),
     ({"action_dt": 0.0}, "action_dt")],
)  # fmt: skip
def test_bad_values_are_refused_naming_the_parameter(change: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PolicyNodeConfig(**change)  # type: ignore[arg-type]
