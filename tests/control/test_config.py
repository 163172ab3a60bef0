"""ControllerConfig: the paper's numbers are the defaults, config/controller.yaml names every field
with the same values, conversions round-trip, and bad values are refused naming the field."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from mof_core import robot_model as rm
from mof_core.control.config import (
    DEFAULT_YAML,
    NODE_NAME,
    SIM_YAML,
    AdmittanceConfig,
    ControllerConfig,
    GuardConfig,
    IKConfig,
    SchedulerConfig,
)

#: Left out of the YAML on purpose: they follow robot_model.HOME_POSITIONS (see the YAML comment).
FOLLOW_HOME = {"ik.torso_nominal", "ik.arm_nominal"}
#: config/controller_sim.yaml differs from the paper's defaults here, and only here (the reason
#: is in that file and in docs/controller.md).
SIM_OVERRIDES = {"admittance.enabled": False, "inputs.command_latency_s": 0.02}


def test_defaults_are_the_papers_values() -> None:
    c = ControllerConfig()
    assert c.rate_hz == 100.0 and c.dt == pytest.approx(0.01)
    assert c.filter.cutoff_hz == 1.0
    a = c.admittance
    assert a.desired_wrench == (0.0,) * 6 and a.force_gain == (0.0,) * 3 and a.mode == "translation_force"
    assert a.stiffness_translational == (300.0,) * 3 and a.stiffness_rotational == (1.0,) * 3
    assert a.damping_translational == (7.0,) * 3 and a.damping_rotational == (0.2,) * 3
    ik = c.ik
    assert (ik.position_weight, ik.orientation_weight) == (10000.0, 10000.0)
    assert (ik.torso_posture_weight, ik.arm_posture_weight, ik.joint_regularization_weight) == (200.0, 0.0, 10.0)
    assert (ik.base_translation_weight, ik.base_rotation_weight, ik.damping) == (5000.0, 5000.0, 1e-6)
    assert (ik.torso_base_limit_x_m, ik.torso_base_limit_y_m) == (0.15, 0.15)
    assert (c.guard.force_limit_n, c.guard.torque_limit_nm) == (120.0, 12.0)
    assert ik.torso_nominal == tuple(rm.HOME_POSITIONS[j] for j in rm.TORSO_JOINTS)


def test_yaml_names_every_field_with_the_default_value() -> None:
    params = yaml.safe_load(DEFAULT_YAML.read_text())[NODE_NAME]["ros__parameters"]
    flat_yaml: dict[str, object] = {}
    for key, value in params.items():
        if isinstance(value, dict):
            flat_yaml.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            flat_yaml[key] = value
    defaults = ControllerConfig().to_flat()
    assert set(defaults) - set(flat_yaml) == FOLLOW_HOME
    assert set(flat_yaml) <= set(defaults)
    for key, value in flat_yaml.items():
        assert value == defaults[key], key
        # ROS refuses an int where the declared parameter is a double: floats stay floats.
        assert type(value) is type(defaults[key]) or (isinstance(value, list) and all(isinstance(v, float) for v in value)), key
    assert ControllerConfig.from_yaml(DEFAULT_YAML) == ControllerConfig()


def test_sim_yaml_overrides_only_what_it_names() -> None:
    params = yaml.safe_load(SIM_YAML.read_text())[NODE_NAME]["ros__parameters"]
    flat = {f"{k}.{kk}": vv for k, v in params.items() for kk, vv in v.items()}
    assert flat == SIM_OVERRIDES
    sim = ControllerConfig.from_yaml(DEFAULT_YAML, SIM_YAML)
    assert sim.admittance.enabled is False and sim.inputs.command_latency_s == 0.02
    default = ControllerConfig()
    assert dataclasses.replace(sim, admittance=default.admittance, inputs=default.inputs) == default
    assert dataclasses.replace(sim.inputs, command_latency_s=0.0) == default.inputs


def test_round_trips() -> None:
    c = ControllerConfig(rate_hz=50.0, ik=IKConfig(ee_gain=0.5), guard=GuardConfig(force_limit_n=80.0))
    assert ControllerConfig.from_json(c.to_json()) == c
    assert ControllerConfig.from_flat(c.to_flat()) == c
    assert ControllerConfig.from_dict(c.to_dict()) == c


def test_save_json(tmp_path) -> None:  # type: ignore[no-untyped-def]
    c = ControllerConfig(filter=dataclasses.replace(ControllerConfig().filter, cutoff_hz=2.0))
    c.save_json(tmp_path / "controller.json")
    assert ControllerConfig.from_json((tmp_path / "controller.json").read_text()) == c


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: ControllerConfig(rate_hz=0.0), "rate_hz"),
        (lambda: ControllerConfig(rate_hz=float("nan")), "rate_hz"),
        (lambda: SchedulerConfig(chunk_timeout_s=-1.0), "scheduler.chunk_timeout_s"),
        (lambda: AdmittanceConfig(stiffness_translational=(300.0, 0.0, 300.0)), "admittance.stiffness_translational[1]"),
        (lambda: AdmittanceConfig(damping_rotational=(0.2, 0.2)), "admittance.damping_rotational"),
        (lambda: AdmittanceConfig(mode="full_force"), "admittance.mode"),
        (lambda: IKConfig(position_weight=-1.0), "ik.position_weight"),
        (lambda: IKConfig(ee_gain=1.5), "ik.ee_gain"),
        (lambda: IKConfig(torso_nominal=(0.0,) * 5), "ik.torso_nominal"),
        (lambda: GuardConfig(torque_limit_nm=float("inf")), "guard.torque_limit_nm"),
    ],
)
def test_bad_values_name_the_field(make, field: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        make()


def test_unknown_keys_are_refused() -> None:
    with pytest.raises(ValueError, match=r"ik.*typo_weight"):
        ControllerConfig.from_flat({"ik.typo_weight": 1.0})
    with pytest.raises(ValueError, match="bogus"):
        ControllerConfig.from_dict({"bogus": 1})


def test_overrides_change_what_they_name_and_refuse_typos() -> None:
    base = ControllerConfig()
    changed = base.with_overrides(["ik.ee_gain=0.05", "inputs.latency_compensation=false", "guard.force_limit_n=90"])
    assert changed.ik.ee_gain == 0.05 and changed.inputs.latency_compensation is False
    assert changed.guard.force_limit_n == 90.0
    flat, before = changed.to_flat(), base.to_flat()
    assert {k for k in flat if flat[k] != before[k]} == {"ik.ee_gain", "inputs.latency_compensation", "guard.force_limit_n"}
    with pytest.raises(ValueError, match=r"ik\.ee_gian"):
        base.with_overrides(["ik.ee_gian=0.05"])
    with pytest.raises(ValueError, match=r"KEY=VALUE"):
        base.with_overrides(["ik.ee_gain"])
    with pytest.raises(ValueError, match="ee_gain"):  # validated like any config
        base.with_overrides(["ik.ee_gain=-1"])
