"""The node stack in one place: which nodes make up the system, their executables and parameter files.

`mof sim` (through `mof_ros.sim_config`, `commands`) and the launch files (``launch/*.launch.py``,
`launch_nodes`) both build their nodes from here, so the two cannot drift: a node, an executable
or a parameter file is added here once, and a run's own parameters (``overrides``: node name →
ROS parameter name → value) are given to both in the same form. Parameter files are given in
order (a later file overrides an earlier one); ``sim_params_files`` are added only in simulation
(the MuJoCo overrides of the paper's real-robot settings). ``sim_time``: the node runs on the
simulator's /clock in simulation (``use_sim_time:=true``); the simulator itself publishes that
clock and steps on the steady clock whatever its own ``use_sim_time`` says. In simulation the
whole stack runs; on a robot only the ``on_robot`` nodes (controller + policy).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
#: where `colcon build` puts the console scripts (what `ros2 run mof_ros <executable>` starts).
INSTALL_LIB = REPO_ROOT / "install" / "mof_ros" / "lib" / "mof_ros"
#: the parameter files in the source tree (installed to share/mof_ros/config/).
CONFIG_DIR = REPO_ROOT / "config"
PACKAGE = "mof_ros"


@dataclass(frozen=True)
class StackNode:
    """One node of the stack: node name = executable name (setup.py ``console_scripts``)."""

    name: str
    #: module whose ``main()`` the executable runs (used when install/ has no executable).
    module: str
    #: parameter files in config/, in order (later ones override earlier ones).
    params_files: tuple[str, ...]
    #: added after ``params_files`` in simulation only.
    sim_params_files: tuple[str, ...] = ()
    #: ``use_sim_time:=true`` in simulation.
    sim_time: bool = True
    #: part of the robot stack (``robot.launch.py``: controller + policy), not only of the simulation.
    on_robot: bool = True

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name:
            raise ValueError(f"node name must be a plain name, got {self.name!r}")
        for f in (*self.params_files, *self.sim_params_files):
            if not f.endswith(".yaml") or "/" in f:
                raise ValueError(f"{self.name}: parameter file {f!r} must be a .yaml file name in config/")

    def executable(self) -> list[str]:
        """The installed executable, or the module's main() without an install."""
        path = INSTALL_LIB / self.name
        if path.exists():
            return [str(path)]
        return [sys.executable, "-c", f"import sys; from {self.module} import main; sys.exit(main())"]

    def params_paths(self, sim: bool, config_dir: Path = CONFIG_DIR) -> list[Path]:
        files = self.params_files + (self.sim_params_files if sim else ())
        return [config_dir / f for f in files]

    def ros_args(self, sim: bool, config_dir: Path = CONFIG_DIR) -> list[str]:
        """``--ros-args`` with the parameter files (those that exist) and, in simulation, sim time."""
        args = ["--ros-args"]
        for path in self.params_paths(sim, config_dir):
            if path.is_file():
                args += ["--params-file", str(path)]
        if sim and self.sim_time:
            args += ["-p", "use_sim_time:=true"]
        return args


#: the stack, in start order (the simulator first: it publishes /clock).
NODES: tuple[StackNode, ...] = (
    StackNode("sim_bridge_node", "sim_bridge.node", ("sim_bridge.yaml",), sim_time=False, on_robot=False),
    StackNode("controller_node", "mof_ros.controller_node", ("controller.yaml",), ("controller_sim.yaml",)),
    StackNode("policy_node", "mof_ros.policy_node", ("policy.yaml",)),
)
NODE_NAMES: tuple[str, ...] = tuple(n.name for n in NODES)


#: a run's parameters on top of the files: node name → ROS parameter name → value.
Overrides = Mapping[str, Mapping[str, Any]]


def node(name: str) -> StackNode:
    for n in NODES:
        if n.name == name:
            return n
    raise KeyError(f"no node {name!r} in the stack; known: {list(NODE_NAMES)}")


def selected(sim: bool) -> tuple[StackNode, ...]:
    """The nodes a run starts, in start order: the whole stack in simulation, else the robot part."""
    return NODES if sim else tuple(n for n in NODES if n.on_robot)


def _checked(sim: bool, overrides: Overrides) -> tuple[StackNode, ...]:
    nodes = selected(sim)
    unknown = sorted(set(overrides) - {n.name for n in nodes})
    if unknown:
        raise ValueError(f"parameters for nodes {unknown} that this run does not start: {[n.name for n in nodes]}")
    return nodes


def parameter_arg(value: Any) -> str:
    """A parameter value as ``-p name:=<text>`` reads it (YAML): ``true``, ``1.6``, ``['a','b']``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(repr(v) if isinstance(v, str) else parameter_arg(v) for v in value) + "]"
    if isinstance(value, (str, int, float)):
        return str(value)
    raise ValueError(f"parameter value {value!r} is not a bool, number, string or list of them")


def parameter_args(values: Mapping[str, Any]) -> list[str]:
    """ROS parameter name → value as command-line arguments: ``-p name:=value`` each."""
    return [arg for name, value in values.items() for arg in ("-p", f"{name}:={parameter_arg(value)}")]


def commands(sim: bool, overrides: Overrides) -> dict[str, list[str]]:
    """Each node's command line, in start order: executable, parameter files, sim time, ``overrides``."""
    return {n.name: [*n.executable(), *n.ros_args(sim=sim), *parameter_args(overrides.get(n.name, {}))]
            for n in _checked(sim, overrides)}


def launch_nodes(sim: bool, config_dir: Path, overrides: Overrides) -> list[dict[str, Any]]:
    """The keyword arguments of each launch_ros ``Node(...)`` of a launch file, in start order.

    ``config_dir``: the installed share/mof_ros/config/. The parameters: the node's files, then its
    sim time, then ``overrides`` (values may be launch substitutions, resolved at launch)."""
    return [
        {
            "package": PACKAGE,
            "executable": n.name,
            "name": n.name,
            "output": "screen",
            "parameters": [
                *[str(path) for path in n.params_paths(sim=sim, config_dir=config_dir)],
                {"use_sim_time": sim and n.sim_time},
                dict(overrides.get(n.name, {})),
            ],
        }
        for n in _checked(sim, overrides)
    ]
