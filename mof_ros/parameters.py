"""ROS 2 parameters of the mof nodes: descriptors, checked parameter files, one place for all three.

What `ros2 param describe` / `ros2 param set` show a user, and what a parameter file may hold:

- **Descriptors.** Every parameter is declared with a description (the comment above it in the
  node's config/*.yaml, which documents it already), a range where one exists
  (`RANGES`: ``floating_point_range`` / ``integer_range``, enforced by rclpy) and
  ``read_only=True`` for all but `DYNAMIC` ones: the nodes read their parameters once at start (the controller builds its
  `ControllerConfig`, the policy loads its checkpoint), so ``ros2 param set /controller_node
  rate_hz 100.0`` is refused ("Trying to set a read-only parameter") instead of answering
  "successful" and changing nothing.
- **Numbers.** An integer given for a floating-point parameter (``rate_hz: 100``, ``-p
  rate_hz:=100``, ``[0, 0, 0]`` for a list of floats) is taken as that float.
- **Parameter files.** Every ``--params-file`` of the node's command line must exist, be YAML, and
  have a section for this node (``controller_node:``, ``/controller_node:`` or a ``/**``
  wildcard); a parameter the node does not have (a typo: ``guard.force_limt_n``) is refused naming
  it and the closest real name; a value outside its range, or a combination `CHECKS` refuses (all
  end-effector weights 0), is refused naming it. `check_params_files` does the file part before
  ``rclpy.init`` (which would raise a raw RCLError on a missing or malformed file).

Refusals raise `ParameterError` (a ValueError) with one line; `mof_ros.runtime.run_node` prints it
and exits non-zero.
"""

from __future__ import annotations

import difflib
import fnmatch
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from rclpy.node import Node

#: parameters rclpy (or ROS tooling) declares or accepts itself: never "unknown".
BUILTIN_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})
BUILTIN_PREFIXES = ("qos_overrides.",)

#: (low, high) of the numeric parameters, per node, inclusive. Bounds are what a sane setup can
#: need, not the defaults' neighbourhood: they catch a slip (``rate_hz: 0.001``, a guard limit of
#: 1e300), not a deliberate change.
RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "controller_node": {
        "rate_hz": (1.0, 1000.0),
        "status_every_n_cycles": (1, 100000),
        "realtime_priority": (0, 99),
        "scheduler.chunk_timeout_s": (0.001, 60.0),
        "scheduler.future_tolerance_s": (0.0, 10.0),
        "scheduler.max_action_dt_s": (0.001, 10.0),
        "scheduler.max_horizon": (2, 100000),
        "scheduler.gripper_tolerance": (0.0, 1.0),
        "scheduler.max_target_distance_m": (0.1, 20.0),
        "scheduler.min_rotation_column_sine": (1e-6, 0.999),
        "inputs.joint_state_timeout_s": (0.001, 10.0),
        "inputs.odom_timeout_s": (0.001, 10.0),
        "inputs.wrench_timeout_s": (0.001, 10.0),
        "inputs.odom_history_s": (0.1, 600.0),
        "inputs.odom_lookup_tolerance_s": (0.0, 10.0),
        "inputs.odom_at_rest_position_m": (0.0, 0.1),
        "inputs.odom_at_rest_angle_rad": (0.0, 0.2),
        "inputs.joint_limit_tolerance_rad": (0.0, 1.0),
        "inputs.odom_max_speed_m_s": (0.01, 100.0),
        "inputs.odom_max_yaw_rate_rad_s": (0.01, 100.0),
        "inputs.odom_jump_margin_m": (0.0, 10.0),
        "inputs.odom_jump_margin_rad": (0.0, 10.0),
        "filter.cutoff_hz": (0.01, 500.0),
        "admittance.max_offset_translation_m": (0.0, 1.0),
        "admittance.max_offset_rotation_rad": (0.0, math.pi),
        "admittance.wrench_filter_hz": (0.0, 1000.0),
        "ik.position_weight": (0.0, 1e9),
        "ik.orientation_weight": (0.0, 1e9),
        "ik.torso_posture_weight": (0.0, 1e9),
        "ik.arm_posture_weight": (0.0, 1e9),
        "ik.joint_regularization_weight": (0.0, 1e9),
        "ik.base_translation_weight": (0.0, 1e9),
        "ik.base_rotation_weight": (0.0, 1e9),
        "ik.damping": (0.0, 1e3),
        "ik.ee_gain": (1e-6, 1.0),
        "ik.posture_gain": (1e-6, 1.0),
        "ik.torso_base_limit_x_m": (0.0, 1.0),
        "ik.torso_base_limit_y_m": (0.0, 1.0),
        "ik.position_limit_gain": (0.0, 1.0),
        "ik.velocity_limit_scale": (0.001, 1.0),
        "ik.qp_iteration_limit": (1, 1000000),
        "ik.qp_primal_tolerance": (1e-12, 1.0),
        "ik.arm_acceleration_limit": (0.001, 10000.0),
        "ik.torso_acceleration_limit": (0.001, 10000.0),
        "ik.base_linear_acceleration_limit": (0.001, 10000.0),
        "ik.base_yaw_acceleration_limit": (0.001, 10000.0),
        # a wrist F/T sensor's range is a few hundred N (ATI Mini45: 580 N): beyond, no guard at all
        "guard.force_limit_n": (1.0, 1000.0),
        "guard.torque_limit_nm": (0.1, 100.0),
        "head.gain": (0.0, 100.0),
    },
    "policy_node": {
        "horizon": (1, 1024),
        "replan_period": (0.01, 60.0),
        "action_dt": (0.001, 10.0),
        "max_obs_age": (0.001, 60.0),
        "obs_tolerance": (0.0, 10.0),
        "check_period": (0.001, 10.0),
        "num_threads": (1, 256),
    },
    "sim_bridge_node": {
        "seed": (-1, 2**31 - 1),
        "image_height": (8, 4096),
        "image_width": (8, 4096),
        "camera_rate": (0.1, 100.0),
        "state_rate": (1.0, 1000.0),
        "real_time_factor": (0.01, 100.0),
        "max_catch_up": (0.001, 1.0),
        "report_period": (0.1, 3600.0),
    },
}


#: parameters a node reads again while running (not read-only; rclpy checks a new value against
#: the range before the node sees it): the simulator's episode seed, read at every reset.
DYNAMIC: dict[str, frozenset[str]] = {"sim_bridge_node": frozenset({"seed"})}


def _ee_weights(values: Mapping[str, Any]) -> str | None:
    if values.get("ik.position_weight", 1.0) == 0.0 and values.get("ik.orientation_weight", 1.0) == 0.0:
        return ("ik.position_weight and ik.orientation_weight are both 0: the end effectors would track "
                "nothing (the controller would only hold its posture)")
    return None


#: checks across parameters, per node: each returns a reason to refuse, or None.
CHECKS: dict[str, tuple[Callable[[Mapping[str, Any]], str | None], ...]] = {"controller_node": (_ee_weights,)}

#: descriptions of parameters whose config/*.yaml has no comment above them.
EXTRA_DESCRIPTIONS: dict[str, dict[str, str]] = {
    "controller_node": {
        "ik.torso_nominal": "nominal torso posture torso_0..5 (rad, 6 floats); default: robot_model.HOME_POSITIONS",
        "ik.arm_nominal": "nominal arm posture right_arm_0..6, left_arm_0..6 (rad, 14 floats); default: HOME_POSITIONS",
    },
    "policy_node": {
        "dtype": "inference precision of the learned policy: fp32 (bf16 / fp16 on a GPU)",
        "joint_states_topic": "sensor_msgs/JointState topic the policy observes",
        "odom_topic": "nav_msgs/Odometry topic the policy observes",
        "camera_topic_template": "sensor_msgs/Image topic of each camera the checkpoint reads ({camera}: its name)",
    },
}


class ParameterError(ValueError):
    """A parameter file or value the node refuses (one line naming it)."""


@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter: its default (fixes the type), description, range, read-only flag."""

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    read_only: bool = True

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("parameter name must not be empty")
        if (self.low is None) != (self.high is None):
            raise ValueError(f"{self.name}: give both ends of the range or neither")
        if self.low is not None and self.high is not None and not self.low <= self.high:
            raise ValueError(f"{self.name}: empty range [{self.low}, {self.high}]")
        if self.low is not None and (isinstance(self.default, bool) or not isinstance(self.default, (int, float))):
            raise ValueError(f"{self.name}: a range needs a numeric default, got {self.default!r}")


# ------------------------------------------------------------------ descriptions from config/*.yaml
def descriptions_from_yaml(path: str | Path, node_name: str, shared: bool = True) -> dict[str, str]:
    """The comment block above each parameter of ``node_name``'s section, by dotted name.

    With ``shared``, a parameter without a comment of its own shares the previous one of its
    section (one comment above ``joint_state_timeout_s``, ``odom_timeout_s``, ``wrench_timeout_s``
    describes all three); without, it gets "".
    """
    out: dict[str, str] = {}
    stack: list[tuple[int, str]] = []  # (indent, key) of the enclosing sections
    pending: list[str] = []
    last_in_section: dict[str, str] = {}
    for raw in Path(path).read_text().splitlines():
        stripped = raw.strip()
        if not stripped:
            continue
        indent = len(raw) - len(raw.lstrip(" "))
        if stripped.startswith("#"):
            pending.append(stripped.lstrip("#").strip())
            continue
        if ":" not in stripped:
            pending.clear()
            continue
        key, _, value = stripped.partition(":")
        key = key.strip()
        while stack and stack[-1][0] >= indent:
            stack.pop()
        path_keys = [k for _, k in stack]
        value = value.split(" #", 1)[0].strip()
        if not value:  # a section
            stack.append((indent, key))
            pending.clear()
            continue
        if len(path_keys) < 2 or path_keys[0].lstrip("/") != node_name or path_keys[1] != "ros__parameters":
            pending.clear()
            continue
        section = ".".join(path_keys[2:])
        dotted = f"{section}.{key}" if section else key
        text = " ".join(p for p in pending if p)
        if text:
            last_in_section[section] = text
        out[dotted] = text or (last_in_section.get(section, "") if shared else "")
        pending.clear()
    return out


def config_file(name: str) -> Path | None:
    """config/<name> of the source tree, else of the installed share/mof_ros/config/; None if neither."""
    source = Path(__file__).resolve().parents[1] / "config" / name
    if source.is_file():
        return source
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:  # pragma: no cover
        return None
    try:
        installed = Path(get_package_share_directory("mof_ros")) / "config" / name
    except PackageNotFoundError:
        return None
    return installed if installed.is_file() else None


def node_specs(node_name: str, defaults: Mapping[str, Any], yaml_name: str | None = None) -> list[ParamSpec]:
    """Specs of a node's parameters: descriptions from its config/*.yaml, ranges from `RANGES`."""
    own: dict[str, str] = {}
    shared: dict[str, str] = {}
    path = config_file(yaml_name or f"{node_name.removesuffix('_node')}.yaml")
    if path is not None:
        own = descriptions_from_yaml(path, node_name, shared=False)
        shared = descriptions_from_yaml(path, node_name)
    extra = EXTRA_DESCRIPTIONS.get(node_name, {})
    ranges = RANGES.get(node_name, {})
    specs = []
    for name, default in defaults.items():
        low, high = ranges.get(name, (None, None))
        text = own.get(name) or extra.get(name) or shared.get(name) or f"{name} (see config/{path.name if path else 'README'})"
        specs.append(ParamSpec(name, default, text, low, high, read_only=name not in DYNAMIC.get(node_name, ())))
    return specs


# ------------------------------------------------------------------ parameter files on the command line
def _parameter_arguments(argv: Sequence[str]) -> list[tuple[str, str]]:
    """The parameter arguments inside ``--ros-args`` (up to a ``--``), in command-line order:
    (``"--params-file"``, path) and (``"-p"``, ``name:=value``)."""
    out: list[tuple[str, str]] = []
    in_ros = False
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--ros-args":
            in_ros = True
        elif arg == "--":
            in_ros = False
        elif in_ros and i + 1 < len(argv) and (arg == "--params-file" or (arg == "-p" and ":=" in argv[i + 1])):
            out.append((arg, argv[i + 1]))
            i += 1
        i += 1
    return out


def params_files(argv: Sequence[str]) -> list[str]:
    """The ``--params-file`` arguments of a ROS command line (inside ``--ros-args``)."""
    return [value for flag, value in _parameter_arguments(argv) if flag == "--params-file"]


def _sections_for(node_name: str, data: Mapping[str, Any]) -> list[str]:
    fqn = f"/{node_name}"
    return [str(k) for k in data if str(k).lstrip("/") == node_name
            or fnmatch.fnmatchcase(fqn, "/" + str(k).lstrip("/"))]


def check_params_files(argv: Sequence[str], node_name: str | None = None) -> None:
    """Every params file exists and is YAML with ``ros__parameters`` sections (and, with
    ``node_name``, has one for that node); `ParameterError` with one line otherwise."""
    import yaml

    for name in params_files(argv):
        path = Path(name)
        if not path.is_file():
            raise ParameterError(f"parameter file {name} does not exist")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            where = getattr(exc, "problem_mark", None)
            at = f" (line {where.line + 1}, column {where.column + 1})" if where is not None else ""
            raise ParameterError(f"parameter file {name} is not valid YAML{at}: "
                                 f"{getattr(exc, 'problem', None) or exc}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ParameterError(f"parameter file {name} cannot be read: {exc}") from None
        if not isinstance(data, dict) or not all(isinstance(v, dict) and "ros__parameters" in v for v in data.values()):
            raise ParameterError(f"parameter file {name} must map node names to 'ros__parameters:' sections")
        if node_name is not None and not _sections_for(node_name, data):
            raise ParameterError(f"parameter file {name} has no section for node {node_name!r} "
                                 f"(its sections: {sorted(map(str, data))})")


def _flatten(prefix: str, data: Mapping[str, Any], out: dict[str, Any]) -> None:
    for key, value in data.items():
        dotted = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, dict):
            _flatten(dotted, value, out)
        else:
            out[dotted] = value


def command_line_parameters(argv: Sequence[str], node_name: str) -> dict[str, tuple[str, Any]]:
    """Every parameter the command line gives ``node_name``: dotted name -> (where, value), in the
    order rcl applies them (``--params-file`` sections and ``-p name:=value``; the last one wins).

    rcl silently keeps an earlier value when a later file gives the same name another type
    (``rate_hz: 100.0`` then ``rate_hz: 100``): reading the files here is what lets the node take
    the integer as a float, and refuse a value of the wrong type, instead of ignoring both.
    """
    import yaml

    out: dict[str, tuple[str, Any]] = {}
    for flag, value in _parameter_arguments(argv):
        if flag == "--params-file":
            data = yaml.safe_load(Path(value).read_text()) or {}
            for section in _sections_for(node_name, data):
                flat: dict[str, Any] = {}
                _flatten("", data[section].get("ros__parameters") or {}, flat)
                out.update({k: (f"parameter file {value}", v) for k, v in flat.items()})
        else:
            key, _, text = value.partition(":=")
            out[key] = (f"-p {value}", yaml.safe_load(text))
    return out


# ------------------------------------------------------------------ declaring
def _is_float(value: Any) -> bool:
    return isinstance(value, float)


def _is_int(value: Any) -> bool:
    """An integer that is not a bool (ROS parameter types keep the two apart; Python does not)."""
    return isinstance(value, int) and not isinstance(value, bool)


def _coerce(default: Any, value: Any) -> Any:
    """An integer (list) given for a float (list) parameter, as float(s); an empty value (YAML
    null: ``-p checkpoint:=``) for a string, as ""; anything else unchanged."""
    if value is None and isinstance(default, str):
        return ""
    if _is_float(default) and _is_int(value):
        return float(value)
    if (isinstance(default, (list, tuple)) and default and all(_is_float(d) for d in default)
            and isinstance(value, (list, tuple)) and value and all(_is_int(v) for v in value)):
        return [float(v) for v in value]
    return value


def _same_type(default: Any, value: Any) -> bool:
    """Whether ``value`` has the ROS parameter type of ``default`` (bool is not an int here)."""
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(default, bool) and isinstance(value, bool)
    if isinstance(default, (list, tuple)):
        if not isinstance(value, (list, tuple)):
            return False
        return not default or not value or all(_same_type(default[0], v) for v in value)
    return type(default) is type(value)


def _wrong_type(node_name: str, spec: ParamSpec, value: Any, where: str = "") -> ParameterError:
    """The refusal of ``value`` for ``spec`` (``where``: the file or ``-p`` argument that gave it)."""
    at = f" ({where})" if where else ""
    return ParameterError(f"{node_name}: parameter {spec.name} = {value!r} has the wrong type{at}; expected "
                          f"{type(spec.default).__name__} like {spec.default!r}")


def _descriptor(spec: ParamSpec) -> Any:
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    descriptor = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if spec.low is not None and spec.high is not None:
        if isinstance(spec.default, float):
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high), step=0.0)]
        else:
            descriptor.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=0)]
    return descriptor


def declare_parameters(node: Node, specs: Sequence[ParamSpec], argv: Sequence[str] | None = None,
                       checks: Sequence[Callable[[Mapping[str, Any]], str | None]] | None = None) -> dict[str, Any]:
    """Declare ``specs`` on ``node`` (descriptors, checked overrides) and return their values.

    ``argv``: the node's command line (default ``sys.argv``), for the parameter-file checks;
    ``checks``: cross-parameter checks (default `CHECKS` of the node's name).
    """
    import sys

    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
    from rclpy.parameter import Parameter

    name = node.get_name()
    argv = list(sys.argv if argv is None else argv)
    check_params_files(argv, name)
    by_name = {s.name: s for s in specs}
    given = command_line_parameters(argv, name)
    # rclpy keeps the values of --params-file and -p here until a parameter is declared
    overrides: dict[str, Any] = getattr(node, "_parameter_overrides", {})
    unknown = sorted(k for k in {*overrides, *given} if k not in by_name and k not in BUILTIN_PARAMETERS
                     and not k.startswith(BUILTIN_PREFIXES))
    if unknown:
        hints = [f"{k!r}" + (f" (did you mean {m[0]!r}?)" if (m := difflib.get_close_matches(k, by_name, n=1)) else "")
                 + (f" in {given[k][0]}" if k in given else "") for k in unknown]
        raise ParameterError(f"{name} has no parameter {', '.join(hints)}")
    for key, (where, raw) in given.items():
        spec = by_name[key] if key in by_name else None
        if spec is None:
            continue
        if isinstance(raw, str) and isinstance(spec.default, float):
            # PyYAML reads 1.0e300 (no exponent sign) as a string; rcl's parser reads a number
            try:
                raw = float(raw)
            except ValueError:
                pass
        coerced = _coerce(spec.default, raw)
        if not _same_type(spec.default, coerced):
            raise _wrong_type(name, spec, raw, where)
        overrides[key] = Parameter(key, value=list(coerced) if isinstance(coerced, tuple) else coerced)
    values: dict[str, Any] = {}
    for spec in specs:
        try:
            values[spec.name] = node.declare_parameter(spec.name, spec.default, _descriptor(spec)).value
        except InvalidParameterValueException:
            got = overrides[spec.name].value if spec.name in overrides else spec.default
            raise ParameterError(f"{name}: parameter {spec.name} = {got!r} is outside [{spec.low}, {spec.high}] "
                                 f"({spec.description})") from None
        except InvalidParameterTypeException:
            raise _wrong_type(name, spec, overrides[spec.name].value if spec.name in overrides else None) from None
    for check in CHECKS.get(name, ()) if checks is None else checks:
        reason = check(values)
        if reason is not None:
            raise ParameterError(f"{name}: {reason}")
    return values


__all__ = [
    "CHECKS", "DYNAMIC", "RANGES", "ParamSpec", "ParameterError", "check_params_files", "command_line_parameters", "config_file",
    "declare_parameters",
    "descriptions_from_yaml", "node_specs", "params_files",
]
