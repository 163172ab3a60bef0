"""launch/*.launch.py agree with `mof sim` and the in-process loop (run against stand-ins of `launch`).

`launch` and `launch_ros` are not on PyPI, so the files cannot run under ``ros2 launch`` on this
machine; tests/ros/_launch_api.py stands in for the part of that API they use (with the real
constructor signatures) and runs them, with the real `mof_ros.stack`, `sim_bridge.tasks` and
the installed share/mof_ros/. What can drift is checked on the nodes they start: the node list,
each node's package, executable, name and parameter files must be `mof sim`'s (sim) or its robot
part (controller + policy, without the simulation overrides); sim time and the run's own
parameters (the task, and what the task sets on the controller: a fixed-base task runs it with
``ik.base_enabled: false``) must be what `mof sim` passes and what the in-process loop
(`sim_controller_config`) uses; the robot launch must remap every topic the two nodes use; and
the files must be installed to share/mof_ros/launch/.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path
from typing import Any

import pytest
from ament_index_python.packages import get_package_share_directory

from mof_ros import sim_config, stack
from sim_bridge.closed_loop import sim_controller_config
from sim_bridge.tasks import TASKS, controller_overrides
from tests.ros._launch_api import LaunchConfiguration, Launched, run_launch_file

REPO_ROOT = Path(__file__).resolve().parents[2]
LAUNCH_DIR = REPO_ROOT / "launch"


def _mof_sim_commands(task: str) -> dict[str, list[str]]:
    cfg = sim_config.SimRunConfig(task=task, checkpoint=None, episodes=1, out_dir=Path("/nonexistent"),
                                  policy="scripted")
    return sim_config.node_commands(cfg)


def _command_parameters(command: list[str]) -> dict[str, str]:
    """The ``-p name:=value`` parameters of a node command line."""
    return dict(command[i + 1].split(":=", 1) for i, a in enumerate(command[:-1]) if a == "-p")


def _launched(launch_file: str, **arguments: str) -> Launched:
    return run_launch_file(LAUNCH_DIR / launch_file, arguments)


def _parameters(node: Any) -> tuple[list[Path], dict[str, Any]]:
    """(parameter files, merged parameter dicts) of a launched node, in its order."""
    files = [Path(p) for p in node.parameters if isinstance(p, str)]
    values: dict[str, Any] = {}
    for p in node.parameters:
        if isinstance(p, dict):
            values.update(p)
    assert len(files) + sum(isinstance(p, dict) for p in node.parameters) == len(node.parameters)
    return files, values


@pytest.mark.parametrize(("launch_file", "sim", "task"),
                         [("sim.launch.py", True, task) for task in sorted(TASKS)] + [("robot.launch.py", False, "serving")])
def test_launch_file_starts_the_stack_nodes_of_mof_sim(launch_file: str, sim: bool, task: str) -> None:
    launched = _launched(launch_file, **({"task": task, "policy": "scripted"} if sim else {}))
    assert launched.module.SIM is sim
    names = [n.name for n in launched.nodes]
    commands = _mof_sim_commands(task)
    if sim:
        assert names == list(commands), "sim.launch.py must start mof sim's nodes, in its order"
    else:
        assert names == ["controller_node", "policy_node"], "robot.launch.py: controller + policy only"
        assert names == [n for n in commands if stack.node(n).on_robot]
    config = Path(get_package_share_directory(stack.PACKAGE)) / "config"
    for node in launched.nodes:
        assert node.package == stack.PACKAGE and node.executable == node.name
        assert node.kwargs.get("output") == "screen"
        command = commands[node.name]
        files, values = _parameters(node)
        want = [Path(a) for i, a in enumerate(command) if command[i - 1] == "--params-file"]
        if sim:  # mof sim passes the same files (from the source tree; the launch file: from share/)
            assert [p.name for p in files] == [p.name for p in want], node.name
        else:  # a robot: the same files without the simulation overrides
            assert [p.name for p in files] == list(stack.node(node.name).params_files), node.name
        assert all(p.parent == config and p.is_file() for p in files), files
        assert values["use_sim_time"] is ("use_sim_time:=true" in command and sim)
        if sim:  # every value the launch file fixes (not a launch argument) is the one mof sim passes
            from_command = {k: v for k, v in _command_parameters(command).items() if k != "use_sim_time"}
            fixed = {k: stack.parameter_arg(v) for k, v in values.items()
                     if not isinstance(v, LaunchConfiguration) and k != "use_sim_time"}
            assert fixed == {k: from_command.get(k) for k in fixed}, node.name
            if node.name == "controller_node":  # no launch argument there: all of mof sim's parameters
                assert fixed == from_command, "the controller's run parameters differ from mof sim's"


@pytest.mark.parametrize("task", sorted(TASKS))
def test_a_fixed_base_task_runs_the_controller_without_the_base_everywhere(task: str) -> None:
    """`Task.fixed_base` → ``ik.base_enabled: false`` in sim.launch.py, in `mof sim` and in the
    in-process loop, from the one rule (`controller_overrides`); a mobile task keeps its base."""
    fixed = TASKS[task].fixed_base
    assert controller_overrides(TASKS[task]) == ({"ik.base_enabled": False} if fixed else {})
    (launched,) = [n for n in _launched("sim.launch.py", task=task).nodes if n.name == "controller_node"]
    _, values = _parameters(launched)
    command = _command_parameters(_mof_sim_commands(task)["controller_node"])
    if fixed:
        assert values["ik.base_enabled"] is False, "sim.launch.py runs a fixed-base task's base"
        assert command["ik.base_enabled"] == "false", "mof sim runs a fixed-base task's base"
    else:
        assert "ik.base_enabled" not in values and "ik.base_enabled" not in command
    # the in-process loop: the parameter files' value (the base on) unless the task turns it off
    assert sim_controller_config().ik.base_enabled is True
    assert sim_controller_config(task).ik.base_enabled is (not fixed)
    if not fixed:  # nothing else changes
        assert sim_controller_config(task) == sim_controller_config()
    assert sim_controller_config(TASKS[task]()).to_flat() == sim_controller_config(task).to_flat()


def test_the_task_rule_refuses_what_is_not_a_task() -> None:
    with pytest.raises(ValueError, match="needs a Task"):
        controller_overrides("lift_tray")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown task 'no_such_task'"):
        sim_controller_config("no_such_task")


def test_run_parameters_reach_the_command_line_and_the_launch_nodes_alike(tmp_path: Path) -> None:
    values = {"flag": False, "rate": 1.6, "n": 3, "path": "/a/b", "cameras": ["head", "left_wrist"]}
    args = stack.parameter_args(values)
    assert args == ["-p", "flag:=false", "-p", "rate:=1.6", "-p", "n:=3", "-p", "path:=/a/b",
                    "-p", "cameras:=['head','left_wrist']"]
    commands = stack.commands(sim=False, overrides={"policy_node": values})
    assert list(commands) == ["controller_node", "policy_node"] and commands["policy_node"][-len(args):] == args
    nodes = stack.launch_nodes(sim=False, config_dir=tmp_path, overrides={"policy_node": values})
    assert [n["name"] for n in nodes] == list(commands) and nodes[1]["parameters"][-1] == values
    # a node the run does not start, or a value ROS cannot take, is refused
    for bad in ({"sim_bridge_node": {"task": "serving"}}, {"no_node": {}}):
        with pytest.raises(ValueError, match="does not start"):
            stack.commands(sim=False, overrides=bad)
        with pytest.raises(ValueError, match="does not start"):
            stack.launch_nodes(sim=False, config_dir=tmp_path, overrides=bad)
    with pytest.raises(ValueError, match="not a bool, number, string"):
        stack.parameter_args({"x": {"nested": 1}})


def test_sim_launch_task_argument_lists_every_task() -> None:
    declared = _launched("sim.launch.py").arguments
    assert {"task", "policy", "checkpoint", "device", "low_dim"} <= set(declared)
    assert sorted(declared["task"].choices) == sorted(TASKS)
    assert declared["task"].default_value == sim_config.DEFAULT_TASK
    with pytest.raises(ValueError, match="not one of"):
        _launched("sim.launch.py", task="no_such_task")


def test_sim_launch_selects_the_loopback_dds_profile_unless_one_is_set() -> None:
    from mof_ros.dds_profile import PROFILE_ENV_VARS, PROFILE_FILE

    env = _launched("sim.launch.py").environment
    assert [e.name for e in env] == list(PROFILE_ENV_VARS)
    config = Path(get_package_share_directory(stack.PACKAGE)) / "config"
    for e in env:  # the value: the variable itself if set, else the installed profile
        assert e.value.name == e.name and Path(e.value.default_value) == config / PROFILE_FILE
        assert (config / PROFILE_FILE).is_file()


def _topic_literals(path: Path) -> set[str]:
    """Every string literal of a node's source that is an absolute ROS name (topics, services)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and re.fullmatch(r"(/[a-z_]+)+", node.value):
            found.add(node.value)
    return found


def test_robot_launch_remaps_every_topic_of_controller_and_policy() -> None:
    launched = _launched("robot.launch.py")
    topics = launched.module.TOPICS
    for node in launched.nodes:
        remapped = {topic: arg.variable_name for topic, arg in node.remappings}
        assert remapped == {topic: arg for arg, topic in topics.items()}, node.name
        assert all(launched.configurations[arg] == topic for arg, topic in topics.items())  # defaults: no change
    # policy_node's topic parameters have their defaults in mof_core/policy_node_config.py
    sources = ("mof_ros/controller_node.py", "mof_ros/policy_node.py", "mof_core/policy_node_config.py")
    used = set().union(*(_topic_literals(REPO_ROOT / source) for source in sources))
    missing = sorted(used - set(topics.values()))
    assert not missing, f"robot.launch.py does not remap {missing}"
    assert len(set(topics.values())) == len(topics)


def test_launch_files_are_installed() -> None:
    share = REPO_ROOT / "install" / "mof_ros" / "share" / "mof_ros"
    for name in ("sim.launch.py", "robot.launch.py"):
        installed = share / "launch" / name
        assert installed.is_file(), f"{installed} is missing: rebuild with scripts/setup"
        assert installed.read_text() == (LAUNCH_DIR / name).read_text()
    assert (share / "config" / "fastdds_localhost.xml").is_file()
