"""launch/*.launch.py agree with `mof sim` (parsed with `ast`: `launch` is not installable here).

`launch` and `launch_ros` are not on PyPI, so the files cannot run on this machine. What can drift
is checked on their source: the node selection (``SELECTED``, evaluated against `mof_ros.stack`)
must be `mof sim`'s node list (sim) or its robot part (controller + policy); each `Node(...)` must
take its package, executable, name and parameter files from the selected `StackNode`; sim time
must be what `mof sim` passes; the robot launch must remap every topic the two nodes use; and the
files must be installed to share/mof_ros/launch/.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path
from typing import Any

import pytest

from mof_ros import sim_config, stack

REPO_ROOT = Path(__file__).resolve().parents[2]
LAUNCH_DIR = REPO_ROOT / "launch"


def _tree(name: str) -> ast.Module:
    return ast.parse((LAUNCH_DIR / name).read_text(), filename=name)


def _assigned(tree: ast.Module, name: str) -> ast.expr:
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == name for t in node.targets):
            return node.value
    raise AssertionError(f"no top-level {name} = ... in the launch file")


def _eval(expr: ast.expr, names: dict[str, Any]) -> Any:
    return eval(compile(ast.Expression(expr), "<launch>", "eval"), {"__builtins__": {"list": list}}, names)


def _node_comprehension(tree: ast.Module) -> ast.ListComp:
    """The `[Node(...) for n in SELECTED]` of generate_launch_description."""
    comps = [c for c in ast.walk(tree) if isinstance(c, ast.ListComp) and isinstance(c.elt, ast.Call)
             and isinstance(c.elt.func, ast.Name) and c.elt.func.id == "Node"]
    assert len(comps) == 1, "the launch file must build its nodes in one comprehension over SELECTED"
    comp = comps[0]
    assert len(comp.generators) == 1 and isinstance(comp.generators[0].iter, ast.Name)
    assert comp.generators[0].iter.id == "SELECTED" and not comp.generators[0].ifs
    return comp


def _mof_sim_commands() -> dict[str, list[str]]:
    cfg = sim_config.SimRunConfig(task="serving", checkpoint=None, episodes=1, out_dir=Path("/nonexistent"),
                                  policy="scripted")
    return sim_config.node_commands(cfg)


@pytest.mark.parametrize(("launch_file", "sim"), [("sim.launch.py", True), ("robot.launch.py", False)])
def test_launch_file_starts_the_stack_nodes_of_mof_sim(launch_file: str, sim: bool, tmp_path: Path) -> None:
    tree = _tree(launch_file)
    assert _eval(_assigned(tree, "SIM"), {}) is sim
    selected = _eval(_assigned(tree, "SELECTED"), {"stack": stack})
    names = [n.name for n in selected]
    commands = _mof_sim_commands()
    if sim:
        assert names == list(commands), "sim.launch.py must start mof sim's nodes, in its order"
    else:
        assert names == ["controller_node", "policy_node"], "robot.launch.py: controller + policy only"
        assert names == [n for n in commands if stack.node(n).on_robot]

    comp = _node_comprehension(tree)
    target = comp.generators[0].target
    assert isinstance(target, ast.Name)
    var = target.id
    call = comp.elt
    assert isinstance(call, ast.Call)
    kw = {k.arg: k.value for k in call.keywords}
    assert ast.unparse(kw["package"]) == "stack.PACKAGE"
    assert ast.unparse(kw["executable"]) == f"{var}.name" and ast.unparse(kw["name"]) == f"{var}.name"
    params = kw["parameters"]
    assert isinstance(params, ast.List)
    paths_call = [e.value for e in params.elts if isinstance(e, ast.Starred)]
    assert len(paths_call) == 1, "the parameter files must come from StackNode.params_paths"
    sim_time = [e for e in params.elts if isinstance(e, ast.Dict)
                and any(isinstance(k, ast.Constant) and k.value == "use_sim_time" for k in e.keys)]
    assert len(sim_time) == 1
    sim_time_expr = sim_time[0].values[[k.value for k in sim_time[0].keys if isinstance(k, ast.Constant)].index("use_sim_time")]
    config = tmp_path / "share" / "config"
    for node in selected:
        inner = paths_call[0]
        assert isinstance(inner, ast.ListComp)
        files = _eval(inner.generators[0].iter, {var: node, "SIM": sim, "config": config})
        want = [Path(a) for i, a in enumerate(commands[node.name]) if commands[node.name][i - 1] == "--params-file"]
        if sim:  # mof sim passes the same files (from the source tree; the launch file: from share/)
            assert [p.name for p in files] == [p.name for p in want], node.name
        else:  # a robot: the same files without the simulation overrides
            assert [p.name for p in files] == list(node.params_files), node.name
        assert all(p.parent == config for p in files)
        assert _eval(sim_time_expr, {var: node, "SIM": sim}) == ("use_sim_time:=true" in commands[node.name] and sim)


def test_sim_launch_task_argument_lists_every_task() -> None:
    from sim_bridge.tasks import TASKS

    tree = _tree("sim.launch.py")
    declared = {}
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and isinstance(call.func, ast.Name) and call.func.id == "DeclareLaunchArgument":
            first = call.args[0]
            assert isinstance(first, ast.Constant)
            declared[first.value] = {k.arg: k.value for k in call.keywords}
    assert {"task", "policy", "checkpoint"} <= set(declared)
    assert sorted(ast.literal_eval(declared["task"]["choices"])) == sorted(TASKS)
    assert ast.literal_eval(declared["task"]["default_value"]) == sim_config.DEFAULT_TASK


def _topic_literals(path: Path) -> set[str]:
    """Every string literal of a node's source that is an absolute ROS name (topics, services)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and re.fullmatch(r"(/[a-z_]+)+", node.value):
            found.add(node.value)
    return found


def test_robot_launch_remaps_every_topic_of_controller_and_policy() -> None:
    topics = ast.literal_eval(_assigned(_tree("robot.launch.py"), "TOPICS"))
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
