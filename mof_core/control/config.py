"""Typed configuration of the whole-body controller, loaded from YAML and saved as JSON.

Every number of the controller is a field here and a parameter in ``config/controller.yaml``
(the defaults below are the paper's values, App. D.3, so the YAML and the code cannot silently
disagree: a test checks that the YAML names every field and reproduces these defaults).

The YAML is a ROS 2 parameters file::

    controller_node:
      ros__parameters:
        rate_hz: 100.0
        ik:
          position_weight: 10000.0
          ...

Nested sections become dotted ROS parameter names (``ik.position_weight``); `to_flat` /
`from_flat` convert between the dataclasses and that flat form, which is how the node declares
and reads its parameters. Each section validates itself in ``__post_init__`` and raises
``ValueError`` naming the offending field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Literal

from mof_core import robot_model
from mof_core.control.realtime import check_priority

#: The node name whose ``ros__parameters`` the YAML file holds.
NODE_NAME = "controller_node"


def _finite(name: str, value: float) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")


def _positive(name: str, value: float) -> None:
    _finite(name, value)
    if value <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    _finite(name, value)
    if value < 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")


def _vector(name: str, value: Any, n: int, check: Any = _finite) -> tuple[float, ...]:
    try:
        items = tuple(float(v) for v in value)
    except TypeError as exc:
        raise ValueError(f"{name} must be a list of {n} numbers, got {value!r}") from exc
    if len(items) != n:
        raise ValueError(f"{name} must have {n} entries, got {len(items)}")
    for i, v in enumerate(items):
        check(f"{name}[{i}]", v)
    return items


@dataclass(frozen=True)
class SchedulerConfig:
    """Chunk scheduling (issue item 1).

    A chunk is stale when ``now - stamp > chunk_timeout_s`` (on arrival it is then rejected;
    while executing, the controller holds once its newest chunk is that old). A chunk stamped
    more than ``future_tolerance_s`` ahead of ``now`` is rejected (a clock mismatch); the same
    tolerance applies to every sensor stamp (joint states, odometry, wrenches), so a sender whose
    clock runs slightly ahead is treated alike on every input.
    """

    chunk_timeout_s: float = 5.0
    future_tolerance_s: float = 0.5
    max_action_dt_s: float = 1.0
    max_horizon: int = 1024
    #: Gripper commands within [−tol, 1 + tol] are clipped to [0, 1]; further out, refused.
    gripper_tolerance: float = 0.25
    #: A target (or look-at point) further than this from the base origin is refused (m):
    #: no reachable target is, garbage (an unnormalized prediction) is.
    max_target_distance_m: float = 3.0
    #: Rotation columns c¹, c² with |c¹×c²| / (|c¹||c²|) (the sine of their angle) below this are
    #: refused: Gram-Schmidt's second axis then comes from a difference of nearly equal vectors,
    #: and an error δ in a column turns the frame by ~δ/sine. At 0.01 (0.57°) a policy's 1e-3
    #: noise already turns it by 0.1 rad; float32's 6e-8 resolution alone is far below that.
    min_rotation_column_sine: float = 0.01

    def __post_init__(self) -> None:
        _positive("scheduler.chunk_timeout_s", self.chunk_timeout_s)
        _positive("scheduler.min_rotation_column_sine", self.min_rotation_column_sine)
        if self.min_rotation_column_sine >= 1.0:
            raise ValueError(f"scheduler.min_rotation_column_sine must be in (0, 1), got {self.min_rotation_column_sine!r}")
        _non_negative("scheduler.gripper_tolerance", self.gripper_tolerance)
        _positive("scheduler.max_target_distance_m", self.max_target_distance_m)
        _non_negative("scheduler.future_tolerance_s", self.future_tolerance_s)
        _positive("scheduler.max_action_dt_s", self.max_action_dt_s)
        if not isinstance(self.max_horizon, int) or self.max_horizon < 2:
            raise ValueError(f"scheduler.max_horizon must be an integer >= 2, got {self.max_horizon!r}")


@dataclass(frozen=True)
class InputConfig:
    """When sensor input is trusted: ages, odometry history, joint-limit tolerance."""

    joint_state_timeout_s: float = 0.1
    odom_timeout_s: float = 0.1
    wrench_timeout_s: float = 0.1
    #: Without fresh wrench readings neither the guard nor the admittance can work: hold.
    require_wrench: bool = True
    #: Length of the /odom history used to anchor a chunk at its stamp.
    odom_history_s: float = 10.0
    #: A chunk stamp may lie this far outside the odometry history (nearest pose is used).
    odom_lookup_tolerance_s: float = 0.05
    #: A chunk stamped before the odometry history, while nothing has been commanded since the
    #: start or the last clock rewind, is anchored at the earliest reading when every stored
    #: reading lies within these of it (the base stood still, so its pose at the stamp is that
    #: one): the readings of the stamp are missing when the controller joined the odometry stream
    #: late or lost readings in a stall right after a reset. Otherwise the chunk is refused.
    odom_at_rest_position_m: float = 0.002
    odom_at_rest_angle_rad: float = 0.005
    #: A joint measured further than this outside its limits is not trusted (hold).
    joint_limit_tolerance_rad: float = 0.05
    #: Odometry discontinuity bound: between two readings Δt apart the base may move at most
    #: ``odom_max_speed_m_s``·Δt + ``odom_jump_margin_m`` and turn at most
    #: ``odom_max_yaw_rate_rad_s``·Δt + ``odom_jump_margin_rad`` (Δt capped at odom_timeout_s).
    #: The RB-Y1's wheels (3.14 rad/s, r 0.1 m, track 0.53 m) give 0.31 m/s and 1.18 rad/s, and
    #: the QP never commands more: the bounds add ~60 % for slip and estimator noise, the
    #: margins a reading's noise. Beyond them the odometry frame itself moved (relocalization,
    #: a driver restart): every target anchored in it is dropped and the robot holds until a
    #: chunk stamped after the jump arrives.
    odom_max_speed_m_s: float = 0.5
    odom_max_yaw_rate_rad_s: float = 2.0
    odom_jump_margin_m: float = 0.02
    odom_jump_margin_rad: float = 0.05
    #: Carry the joint states and odometry forward from their stamps to the cycle's time with the
    #: controller's own commands sent since (`mof_core.control.latency`): the IK then closes its
    #: loop on the present, not on a reading tens of ms old.
    latency_compensation: bool = True
    #: How long a command takes to reach the robot (s): commands sent this long before a
    #: reading's stamp are not yet in it either. 0: the reading shows every earlier command.
    command_latency_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("odom_max_speed_m_s", "odom_max_yaw_rate_rad_s", "odom_jump_margin_m", "odom_jump_margin_rad"):
            _positive(f"inputs.{name}", getattr(self, name))
        _positive("inputs.joint_state_timeout_s", self.joint_state_timeout_s)
        _positive("inputs.odom_timeout_s", self.odom_timeout_s)
        _positive("inputs.wrench_timeout_s", self.wrench_timeout_s)
        if not isinstance(self.require_wrench, bool):
            raise ValueError(f"inputs.require_wrench must be a bool, got {self.require_wrench!r}")
        _positive("inputs.odom_history_s", self.odom_history_s)
        _non_negative("inputs.odom_lookup_tolerance_s", self.odom_lookup_tolerance_s)
        _non_negative("inputs.odom_at_rest_position_m", self.odom_at_rest_position_m)
        _non_negative("inputs.odom_at_rest_angle_rad", self.odom_at_rest_angle_rad)
        _non_negative("inputs.joint_limit_tolerance_rad", self.joint_limit_tolerance_rad)
        if not isinstance(self.latency_compensation, bool):
            raise ValueError(f"inputs.latency_compensation must be a bool, got {self.latency_compensation!r}")
        _non_negative("inputs.command_latency_s", self.command_latency_s)
        if self.command_latency_s > 1.0:
            raise ValueError(f"inputs.command_latency_s must be <= 1 s, got {self.command_latency_s!r}")


@dataclass(frozen=True)
class FilterConfig:
    """First-order low-pass on the interpolated targets (issue item 2)."""

    cutoff_hz: float = 1.0

    def __post_init__(self) -> None:
        _positive("filter.cutoff_hz", self.cutoff_hz)


@dataclass(frozen=True)
class AdmittanceConfig:
    """Admittance on each wrist (issue item 3), per axis of the tool frame.

    D ẋ + K x = (1 + D k_f) (F - F_d) on the translational axes ("translation_force" mode: the
    direct force-control term k_f acts on translation only), D_r θ̇ + K_r θ = τ - τ_d on the
    rotational ones. The offsets are clipped to the ``max_offset_*`` norms.
    """

    enabled: bool = True
    mode: Literal["translation_force"] = "translation_force"
    desired_wrench: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    stiffness_translational: tuple[float, ...] = (300.0, 300.0, 300.0)
    stiffness_rotational: tuple[float, ...] = (1.0, 1.0, 1.0)
    damping_translational: tuple[float, ...] = (7.0, 7.0, 7.0)
    damping_rotational: tuple[float, ...] = (0.2, 0.2, 0.2)
    force_gain: tuple[float, ...] = (0.0, 0.0, 0.0)
    max_offset_translation_m: float = 0.1
    max_offset_rotation_rad: float = 0.5
    #: First-order low-pass on the wrench the admittance reads (Hz; 0 = raw readings). The guard
    #: always judges the raw readings.
    wrench_filter_hz: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"admittance.enabled must be a bool, got {self.enabled!r}")
        if self.mode != "translation_force":
            raise ValueError(f"admittance.mode must be 'translation_force', got {self.mode!r}")
        set_ = object.__setattr__
        set_(self, "desired_wrench", _vector("admittance.desired_wrench", self.desired_wrench, 6))
        for name in ("stiffness_translational", "stiffness_rotational", "damping_translational", "damping_rotational"):
            set_(self, name, _vector(f"admittance.{name}", getattr(self, name), 3, _positive))
        set_(self, "force_gain", _vector("admittance.force_gain", self.force_gain, 3, _non_negative))
        _positive("admittance.max_offset_translation_m", self.max_offset_translation_m)
        _positive("admittance.max_offset_rotation_rad", self.max_offset_rotation_rad)
        _non_negative("admittance.wrench_filter_hz", self.wrench_filter_hz)


_HOME_TORSO = tuple(float(robot_model.HOME_POSITIONS[j]) for j in robot_model.TORSO_JOINTS)
_HOME_ARMS = tuple(
    float(robot_model.HOME_POSITIONS[j]) for j in robot_model.RIGHT_ARM_JOINTS + robot_model.LEFT_ARM_JOINTS
)


@dataclass(frozen=True)
class IKConfig:
    """Whole-body differential IK QP (issue item 4), in pin-pink's cost convention.

    A task with cost vector w contributes ½‖W (J Δq − α e)‖², W = diag(w): costs multiply the
    residual, so their squares weigh the objective (see ``ik_qp``).
    """

    position_weight: float = 10000.0
    orientation_weight: float = 10000.0
    torso_posture_weight: float = 200.0
    arm_posture_weight: float = 0.0
    joint_regularization_weight: float = 10.0
    #: The paper's base weights: they penalize the base's displacement over one control period
    #: in a velocity-space objective, so the displacement QP applies them times dt (``ik_qp``).
    base_translation_weight: float = 5000.0
    base_rotation_weight: float = 5000.0
    damping: float = 1e-6
    #: Task gains α ∈ (0, 1] (1 = dead-beat: close the error in one cycle). The IK closes its
    #: loop on the measured joints, through the joint servos' lag: dead-beat gains oscillate on
    #: the simulated RB-Y1 (position servos kp 4000, kv 400 on 10 kg·m² armatures, ~0.1 s
    #: lag); 0.15 (15 s⁻¹) with the targets' motion fed forward tracks to a few mm, and the
    #: heavy torso needs a slow posture pull (see docs/controller.md for the measurements).
    ee_gain: float = 0.15
    posture_gain: float = 0.02
    #: Feed the commanded targets' motion forward (tracks moving targets without lag).
    feedforward: bool = True
    #: False: the base is held (v = ω = 0), for fixed-base tasks; only the upper body moves.
    base_enabled: bool = True
    torso_nominal: tuple[float, ...] = _HOME_TORSO
    arm_nominal: tuple[float, ...] = _HOME_ARMS
    #: |x|, |y| of the torso frame's origin in the base frame (m).
    torso_base_limit_x_m: float = 0.15
    torso_base_limit_y_m: float = 0.15
    torso_frame: str = "link_torso_5"
    #: Pink's ConfigurationLimit gain: Δq ≤ g (q_max − q).
    position_limit_gain: float = 0.5
    #: Multiplies every joint and wheel velocity limit of robot_model (≤ 1).
    velocity_limit_scale: float = 1.0
    qp_iteration_limit: int = 1000
    qp_primal_tolerance: float = 1e-6
    #: Acceleration bounds around the previous command, |u − u_prev| ≤ a_max·dt (not in the
    #: paper). Without them a target that steps 5 cm moved a joint from 0 to 1.5 rad/s in one
    #: 10 ms cycle (0.3 m: 3.1 rad/s, its limit). Arms 10 rad/s² (below the 7.5–20 rad/s² of
    #: common 7-DoF arms' datasheets, e.g. Franka's): an arm joint reaches 1 rad/s in 0.1 s, far
    #: above what the 1 Hz-filtered targets need. Torso 5 rad/s²: it carries both arms. Base
    #: 1 m/s² and 2 rad/s²: the top speed (0.31 m/s, 1.18 rad/s) in 0.3–0.6 s, gentle for a
    #: base carrying a torso 1.2 m high. A hold still commands zero at once (a stop).
    arm_acceleration_limit: float = 10.0
    torso_acceleration_limit: float = 5.0
    base_linear_acceleration_limit: float = 1.0
    base_yaw_acceleration_limit: float = 2.0

    def __post_init__(self) -> None:
        for name in (
            "arm_acceleration_limit",
            "torso_acceleration_limit",
            "base_linear_acceleration_limit",
            "base_yaw_acceleration_limit",
        ):
            _positive(f"ik.{name}", getattr(self, name))
        for name in (
            "position_weight",
            "orientation_weight",
            "torso_posture_weight",
            "arm_posture_weight",
            "joint_regularization_weight",
            "base_translation_weight",
            "base_rotation_weight",
        ):
            _non_negative(f"ik.{name}", getattr(self, name))
        _positive("ik.damping", self.damping)
        for name in ("ee_gain", "posture_gain", "position_limit_gain", "velocity_limit_scale"):
            value = getattr(self, name)
            _positive(f"ik.{name}", value)
            if value > 1.0:
                raise ValueError(f"ik.{name} must be in (0, 1], got {value!r}")
        if not isinstance(self.feedforward, bool):
            raise ValueError(f"ik.feedforward must be a bool, got {self.feedforward!r}")
        if not isinstance(self.base_enabled, bool):
            raise ValueError(f"ik.base_enabled must be a bool, got {self.base_enabled!r}")
        object.__setattr__(self, "torso_nominal", _vector("ik.torso_nominal", self.torso_nominal, 6))
        object.__setattr__(self, "arm_nominal", _vector("ik.arm_nominal", self.arm_nominal, 14))
        _positive("ik.torso_base_limit_x_m", self.torso_base_limit_x_m)
        _positive("ik.torso_base_limit_y_m", self.torso_base_limit_y_m)
        if not isinstance(self.torso_frame, str) or not self.torso_frame:
            raise ValueError(f"ik.torso_frame must be a frame name, got {self.torso_frame!r}")
        if not isinstance(self.qp_iteration_limit, int) or self.qp_iteration_limit < 1:
            raise ValueError(f"ik.qp_iteration_limit must be an integer >= 1, got {self.qp_iteration_limit!r}")
        _positive("ik.qp_primal_tolerance", self.qp_primal_tolerance)


@dataclass(frozen=True)
class GuardConfig:
    """Wrench safety guard (issue item 5)."""

    force_limit_n: float = 120.0
    torque_limit_nm: float = 12.0

    def __post_init__(self) -> None:
        _positive("guard.force_limit_n", self.force_limit_n)
        _positive("guard.torque_limit_nm", self.torque_limit_nm)


@dataclass(frozen=True)
class HeadConfig:
    """Pointing the head at the 23-D layout's look-at point (proportional, outside the QP)."""

    look_at_enabled: bool = True
    gain: float = 2.0

    def __post_init__(self) -> None:
        if not isinstance(self.look_at_enabled, bool):
            raise ValueError(f"head.look_at_enabled must be a bool, got {self.look_at_enabled!r}")
        _positive("head.gain", self.gain)


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the whole-body controller needs; see the section classes."""

    rate_hz: float = 100.0
    #: MJCF of the robot ("" → mof_core.robot_model.resolve_model_path's default order).
    model_path: str = ""
    #: Publish /wbc/status every this many cycles (10 → 10 Hz at 100 Hz).
    status_every_n_cycles: int = 1
    #: SCHED_FIFO priority of the control thread (1–99, where permitted); 0: normal scheduling
    #: (`mof_core.control.realtime`).
    realtime_priority: int = 0
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    inputs: InputConfig = field(default_factory=InputConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    admittance: AdmittanceConfig = field(default_factory=AdmittanceConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    guard: GuardConfig = field(default_factory=GuardConfig)
    head: HeadConfig = field(default_factory=HeadConfig)

    def __post_init__(self) -> None:
        _positive("rate_hz", self.rate_hz)
        if not isinstance(self.model_path, str):
            raise ValueError(f"model_path must be a string, got {self.model_path!r}")
        if not isinstance(self.status_every_n_cycles, int) or self.status_every_n_cycles < 1:
            raise ValueError(f"status_every_n_cycles must be an integer >= 1, got {self.status_every_n_cycles!r}")
        check_priority(self.realtime_priority)

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return 1.0 / self.rate_hz

    # -- conversions ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Nested plain dict (tuples → lists), the JSON form."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    def save_json(self, path: str | pathlib.Path) -> None:
        pathlib.Path(path).write_text(self.to_json() + "\n")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ControllerConfig:
        """Build from a nested dict; unknown keys raise ValueError naming them."""
        if not isinstance(data, dict):
            raise ValueError(f"controller config must be a mapping, got {type(data).__name__}")
        kwargs: dict[str, Any] = {}
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"unknown controller config keys: {unknown}")
        for name, value in data.items():
            section_type = _SECTIONS.get(name)
            if section_type is None:
                kwargs[name] = value
                continue
            if not isinstance(value, dict):
                raise ValueError(f"controller config section {name!r} must be a mapping, got {value!r}")
            section_fields = {f.name for f in fields(section_type)}
            bad = sorted(set(value) - section_fields)
            if bad:
                raise ValueError(f"unknown keys in controller config section {name!r}: {bad}")
            kwargs[name] = section_type(**value)
        return cls(**kwargs)

    @classmethod
    def from_json(cls, text: str) -> ControllerConfig:
        return cls.from_dict(json.loads(text))

    def to_flat(self) -> dict[str, Any]:
        """Dotted names → values (lists for vectors): the ROS parameter form."""
        flat: dict[str, Any] = {}
        for key, value in self.to_dict().items():
            if isinstance(value, dict):
                for sub, v in value.items():
                    flat[f"{key}.{sub}"] = v
            else:
                flat[key] = value
        return flat

    @classmethod
    def from_flat(cls, flat: dict[str, Any]) -> ControllerConfig:
        """Inverse of `to_flat`; missing names keep their defaults."""
        nested: dict[str, Any] = {}
        for key, value in flat.items():
            if "." in key:
                section, sub = key.split(".", 1)
                nested.setdefault(section, {})[sub] = _unlist(value)
            else:
                nested[key] = _unlist(value)
        return cls.from_dict(nested)

    def with_overrides(self, overrides: Sequence[str]) -> ControllerConfig:
        """A copy with ``section.key=value`` overrides (values parsed as YAML), validated.

        ``config.with_overrides(["ik.ee_gain=0.05"])``: the parameter names of the YAML files;
        an unknown name is a ValueError (a typo must not be silently ignored).
        """
        import yaml

        flat = self.to_flat()
        for item in overrides:
            key, sep, text = item.partition("=")
            if not sep or not key:
                raise ValueError(f"controller override {item!r} is not KEY=VALUE")
            if key not in flat:
                raise ValueError(f"controller override {item!r}: no parameter {key!r} (see config/controller.yaml)")
            flat[key] = yaml.safe_load(text)
        return ControllerConfig.from_flat(flat)

    @classmethod
    def from_yaml(cls, *paths: str | pathlib.Path, node_name: str = NODE_NAME) -> ControllerConfig:
        """Load the ``<node_name>: ros__parameters:`` block of ROS 2 parameters files.

        Several files merge as several ``--params-file`` arguments do: a later file overrides
        the parameters it names (e.g. ``from_yaml(DEFAULT_YAML, SIM_YAML)``).
        """
        import yaml

        if not paths:
            raise ValueError("from_yaml needs at least one parameters file")
        merged: dict[str, Any] = {}
        for path in map(pathlib.Path, paths):
            data = yaml.safe_load(path.read_text())
            try:
                params = data[node_name]["ros__parameters"]
            except (KeyError, TypeError) as exc:
                raise ValueError(f"{path}: no '{node_name}: ros__parameters:' block") from exc
            for key, value in params.items():
                if key == "use_sim_time":
                    continue
                if isinstance(value, dict) and isinstance(merged.get(key), dict):
                    merged[key] = {**merged[key], **value}
                else:
                    merged[key] = value
        return cls.from_dict(merged)


def _unlist(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


_SECTIONS: dict[str, type] = {
    "scheduler": SchedulerConfig,
    "inputs": InputConfig,
    "filter": FilterConfig,
    "admittance": AdmittanceConfig,
    "ik": IKConfig,
    "guard": GuardConfig,
    "head": HeadConfig,
}

#: Default location of the node's parameters file in the source tree.
DEFAULT_YAML = pathlib.Path(__file__).resolve().parents[2] / "config" / "controller.yaml"
#: Overrides for the MuJoCo simulator, applied after DEFAULT_YAML.
SIM_YAML = DEFAULT_YAML.with_name("controller_sim.yaml")
