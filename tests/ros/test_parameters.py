"""Node parameters as a ROS 2 user sees them (issue 13, items 9 and 10).

Real node processes: a parameter file with a typo, an unreasonable value, a wrong node name, a
missing or malformed file each stop the node with a non-zero exit and one line naming the
problem (no traceback); a running node answers rclpy's parameter services with a description,
range and read-only flag for every parameter, refuses `set_parameters` on a read-only one, and
takes an integer for a double parameter (``rate_hz: 100``).
"""

from __future__ import annotations

import re
import subprocess
import time
from pathlib import Path

import pytest

from mof_ros.parameters import ParameterError, check_params_files, descriptions_from_yaml, params_files
from tests.ros.rosutil import REPO_ROOT, RosProbe, executable, processes, read_logs, wait_for_nodes

pytestmark = pytest.mark.ros

CONTROLLER_YAML = str(REPO_ROOT / "config" / "controller.yaml")


def test_every_controller_parameter_in_the_yaml_has_a_description() -> None:
    from mof_core.control.config import ControllerConfig

    own = descriptions_from_yaml(CONTROLLER_YAML, "controller_node")
    flat = ControllerConfig().to_flat()
    in_yaml = [k for k in flat if k in own]
    assert len(in_yaml) >= len(flat) - 2  # the two nominal postures are left out of the YAML on purpose
    assert all(own[k] for k in in_yaml), [k for k in in_yaml if not own[k]]
    assert own["guard.force_limit_n"].startswith("Latch when |force|")


def test_params_file_checks(tmp_path: Path) -> None:
    argv = ["exe", "--ros-args", "--params-file", "a.yaml", "-p", "x:=1", "--", "--params-file", "not-ros.yaml"]
    assert params_files(argv) == ["a.yaml"]
    with pytest.raises(ParameterError, match=r"parameter file .*nowhere.yaml does not exist"):
        check_params_files(["exe", "--ros-args", "--params-file", str(tmp_path / "nowhere.yaml")])
    bad = tmp_path / "bad.yaml"
    bad.write_text("controller_node:\n  ros__parameters:\n    rate_hz: [1, 2\n")
    with pytest.raises(ParameterError, match=r"bad.yaml is not valid YAML \(line"):
        check_params_files(["exe", "--ros-args", "--params-file", str(bad)])
    other = tmp_path / "other.yaml"
    other.write_text("controler_node:\n  ros__parameters:\n    rate_hz: 100.0\n")
    with pytest.raises(ParameterError, match=r"no section for node 'controller_node' \(its sections: \['controler_node'\]\)"):
        check_params_files(["exe", "--ros-args", "--params-file", str(other)], "controller_node")
    wildcard = tmp_path / "all.yaml"
    wildcard.write_text("/**:\n  ros__parameters:\n    use_sim_time: true\n")
    check_params_files(["exe", "--ros-args", "--params-file", str(wildcard)], "controller_node")


def test_command_line_parameters_are_read_in_rcl_order(tmp_path: Path) -> None:
    """Files and ``-p`` in command-line order (the last one wins), only inside ``--ros-args``,
    only this node's sections, each value with where it came from."""
    from mof_ros.parameters import command_line_parameters

    first = tmp_path / "first.yaml"
    first.write_text("controller_node:\n  ros__parameters:\n    rate_hz: 50.0\n    guard:\n      force_limit_n: 80.0\n"
                     "policy_node:\n  ros__parameters:\n    horizon: 8\n")
    later = tmp_path / "later.yaml"
    later.write_text("/**:\n  ros__parameters:\n    rate_hz: 100\n")
    argv = ["exe", "-p", "outside:=1", "--ros-args", "--params-file", str(first), "-p", "rate_hz:=20.0",
            "-p", "not-an-assignment", "--params-file", str(later), "-p", "guard.force_limit_n:=90.0", "--",
            "-p", "after:=1", "--params-file", str(first)]
    assert command_line_parameters(argv, "controller_node") == {
        "rate_hz": (f"parameter file {later}", 100),
        "guard.force_limit_n": ("-p guard.force_limit_n:=90.0", 90.0),
    }
    assert command_line_parameters(argv[:8], "controller_node")["rate_hz"] == ("-p rate_hz:=20.0", 20.0)
    assert command_line_parameters(argv, "policy_node") == {"horizon": (f"parameter file {first}", 8),
                                                           "rate_hz": (f"parameter file {later}", 100),
                                                           "guard.force_limit_n": ("-p guard.force_limit_n:=90.0", 90.0)}


def _run_controller(extra: str | None, tmp_path: Path, env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    cmd = [executable("controller_node"), "--ros-args", "--params-file", CONTROLLER_YAML]
    if extra is not None:
        path = tmp_path / "extra.yaml"
        path.write_text(extra)
        cmd += ["--params-file", str(path)]
    cmd += list(args)
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180, cwd=REPO_ROOT)


def _declare_in_process(tmp_path: Path, text: str, domain: int) -> dict[str, object]:
    """Declare the controller's parameters on a real rclpy node whose command line has the files."""
    from mof_core.control.config import ControllerConfig
    from mof_ros.parameters import declare_parameters, node_specs

    path = tmp_path / "extra.yaml"
    path.write_text(text)
    argv = ["controller_node", "--ros-args", "--params-file", CONTROLLER_YAML, "--params-file", str(path)]
    with RosProbe(domain, "controller_node", args=argv) as probe:
        return declare_parameters(probe.node, node_specs("controller_node", ControllerConfig().to_flat()), argv)


_BAD_VALUES = {
    "typo": ("controller_node:\n  ros__parameters:\n    guard:\n      force_limt_n: 50.0\n",
             r"no parameter 'guard\.force_limt_n' \(did you mean 'guard\.force_limit_n'\?\)"),
    "rate": ("controller_node:\n  ros__parameters:\n    rate_hz: 0.001\n", r"rate_hz = 0\.001 is outside \[1\.0, 1000\.0\]"),
    "guard": ("controller_node:\n  ros__parameters:\n    guard:\n      force_limit_n: 1.0e300\n",
              r"guard\.force_limit_n = 1e\+300 is outside"),
    "weights": ("controller_node:\n  ros__parameters:\n    ik:\n      position_weight: 0.0\n      orientation_weight: 0.0\n",
                r"ik\.position_weight and ik\.orientation_weight are both 0"),
    "type": ("controller_node:\n  ros__parameters:\n    rate_hz: fast\n", r"rate_hz = 'fast' has the wrong type \(parameter file"),
    "node name": ("controler_node:\n  ros__parameters:\n    rate_hz: 100.0\n", r"has no section for node 'controller_node'"),
}


@pytest.mark.parametrize("case", list(_BAD_VALUES))
def test_bad_parameter_values_are_refused_naming_them(case: str, tmp_path: Path, ros_domain_id: int) -> None:
    text, reason = _BAD_VALUES[case]
    with pytest.raises(ParameterError, match=reason):
        _declare_in_process(tmp_path, text, ros_domain_id)


def test_integers_are_taken_for_floats(tmp_path: Path, ros_domain_id: int) -> None:
    text = "controller_node:\n  ros__parameters:\n    rate_hz: 50\n    admittance:\n      force_gain: [0, 0, 1]\n"
    values = _declare_in_process(tmp_path, text, ros_domain_id)
    assert values["rate_hz"] == 50.0 and isinstance(values["rate_hz"], float)  # controller.yaml has 100.0
    assert values["admittance.force_gain"] == [0.0, 0.0, 1.0]


@pytest.mark.parametrize("case", ["typo", "malformed"])
def test_bad_parameter_file_stops_the_node_process_with_one_line(case: str, ros_env: dict[str, str], tmp_path: Path) -> None:
    text, reason = {
        "typo": _BAD_VALUES["typo"],
        "malformed": ("controller_node:\n  ros__parameters:\n    rate_hz: [100\n", r"extra\.yaml is not valid YAML"),
    }[case]
    out = _run_controller(text, tmp_path, ros_env)
    assert out.returncode not in (0, None), out.stderr[-2000:]
    assert "Traceback" not in out.stderr and "RCLError" not in out.stderr, out.stderr[-3000:]
    matching = [line for line in out.stderr.splitlines() if re.search(reason, line)]
    assert len(matching) == 1, out.stderr[-3000:]


def test_missing_parameter_file_is_one_line(ros_env: dict[str, str], tmp_path: Path) -> None:
    out = _run_controller(None, tmp_path, ros_env, "--params-file", str(tmp_path / "nowhere.yaml"))
    assert out.returncode not in (0, None)
    assert "Traceback" not in out.stderr and "RCLError" not in out.stderr, out.stderr[-3000:]
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "nowhere.yaml does not exist" in lines[0], out.stderr[-3000:]


def _service_client(node, srv_type, name: str, executor, timeout: float = 30.0):
    client = node.create_client(srv_type, name)
    deadline = time.monotonic() + timeout
    while not client.service_is_ready() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
    assert client.service_is_ready(), f"service {name} did not appear"
    return client


def _call(executor, client, request, timeout: float = 30.0):
    future = client.call_async(request)
    deadline = time.monotonic() + timeout
    while not future.done() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
    assert future.done(), f"no answer from {client.srv_name}"
    return future.result()


def test_running_nodes_describe_and_protect_their_parameters(ros_env, ros_domain_id, tmp_path) -> None:
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters, SetParameters

    int_rate = tmp_path / "int_rate.yaml"
    int_rate.write_text("controller_node:\n  ros__parameters:\n    rate_hz: 100\n    guard:\n      torque_limit_nm: 12\n")
    commands = [
        [executable("controller_node"), "--ros-args", "--params-file", CONTROLLER_YAML, "--params-file", str(int_rate)],
        [executable("policy_node"), "--ros-args", "--params-file", str(REPO_ROOT / "config" / "policy.yaml"),
         "-p", "policy:=scripted", "-p", "task:=lift_tray"],
        [executable("sim_bridge_node"), "--ros-args", "--params-file", str(REPO_ROOT / "config" / "sim_bridge.yaml"),
         "-p", "low_dim:=true", "-p", "state_rate:=50"],
    ]
    names = ["controller_node", "policy_node", "sim_bridge_node"]
    logs = tmp_path / "logs"
    with processes(*commands, env=ros_env, log_dir=logs) as procs:
        try:
            wait_for_nodes(ros_domain_id, names, timeout=120)
        except TimeoutError:
            raise AssertionError(read_logs(logs)) from None
        with RosProbe(ros_domain_id, "mof_test_param_probe") as probe:
            node, executor = probe.node, probe.executor
            described = {}
            for target in names:
                listed = _call(executor, _service_client(node, ListParameters, f"/{target}/list_parameters", executor),
                               ListParameters.Request())
                params = [n for n in listed.result.names if n != "use_sim_time" and not n.startswith("qos_overrides.")]
                assert params, target
                req = DescribeParameters.Request(names=params)
                got = _call(executor, _service_client(node, DescribeParameters, f"/{target}/describe_parameters", executor), req)
                described[target] = {d.name: d for d in got.descriptors}
                no_text = [d.name for d in got.descriptors if not d.description]
                writable = [d.name for d in got.descriptors if not d.read_only]
                assert not no_text, f"{target}: parameters without a description: {no_text}"
                # read once at start, so read-only; only the sim's episode seed is read at every reset
                assert writable == (["seed"] if target == "sim_bridge_node" else []), f"{target}: {writable}"
            rate = described["controller_node"]["rate_hz"]
            assert [(r.from_value, r.to_value) for r in rate.floating_point_range] == [(1.0, 1000.0)]
            assert rate.description.startswith("Control rate (Hz)")
            assert described["policy_node"]["horizon"].integer_range[0].to_value == 1024

            getter = _service_client(node, GetParameters, "/controller_node/get_parameters", executor)
            values = _call(executor, getter, GetParameters.Request(names=["rate_hz", "guard.torque_limit_nm"])).values
            assert [(v.type, v.double_value) for v in values] == [(ParameterType.PARAMETER_DOUBLE, 100.0),
                                                                    (ParameterType.PARAMETER_DOUBLE, 12.0)]
            setter = _service_client(node, SetParameters, "/controller_node/set_parameters", executor)
            value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=50.0)
            result = _call(executor, setter, SetParameters.Request(parameters=[Parameter(name="rate_hz", value=value)]))
            assert not result.results[0].successful and "read-only" in result.results[0].reason
            after = _call(executor, getter, GetParameters.Request(names=["rate_hz"])).values[0]
            assert after.double_value == 100.0
            # the one dynamic parameter: a value in range is applied, one outside refused
            seed_setter = _service_client(node, SetParameters, "/sim_bridge_node/set_parameters", executor)
            results = []
            for seed in (7, -5):
                req = SetParameters.Request(parameters=[Parameter(name="seed", value=ParameterValue(
                    type=ParameterType.PARAMETER_INTEGER, integer_value=seed))])
                results.append(_call(executor, seed_setter, req).results[0])
            assert results[0].successful and not results[1].successful, results
            assert all(p.poll() is None for p in procs), read_logs(logs)
