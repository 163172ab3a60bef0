"""``ros2 launch mof_ros sim.launch.py task:=serving``: the simulated stack (sim + controller + policy).

The nodes, their executables and their parameter files come from `mof_ros.stack`
(`stack.launch_nodes`), the same table `mof sim` starts, with the same parameters on top: the
task's controller parameters (`sim_bridge.tasks.controller_overrides`: a fixed-base task runs
the controller with ``ik.base_enabled: false``) are applied once the ``task`` argument is known
(`OpaqueFunction`). tests/ros/test_launch_files.py runs this file against stand-ins of `launch`
and compares its nodes with `mof sim`'s. In simulation every node but the simulator runs on the
simulator's /clock (``use_sim_time``), and the parameter files include the simulation overrides
(``controller_sim.yaml``). The loopback-only Fast DDS profile is selected unless one is set.

Arguments: ``task`` (lift_tray, serving, pouring), ``policy`` (learned: run ``checkpoint``;
scripted: the task's scripted demonstrator), ``checkpoint`` (a `mof train` checkpoint directory),
``device`` (cpu, cuda), ``low_dim`` (true: the simulator renders no cameras, for checkpoints that
read no images). What `mof sim` adds on top (recording, episodes, the success check) is not part
of a launch: run `mof sim` for that.
"""

from __future__ import annotations

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction, SetEnvironmentVariable
from launch.substitutions import EnvironmentVariable, LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchContext, LaunchDescription
from mof_ros import stack
from mof_ros.dds_profile import PROFILE_ENV_VARS, PROFILE_FILE
from mof_ros.sim_config import DEFAULT_TASK, POLICY_KINDS
from sim_bridge.tasks import TASKS, controller_overrides, make_task

SIM = True


def _config_dir() -> Path:
    return Path(get_package_share_directory(stack.PACKAGE)) / "config"


def _nodes(context: LaunchContext) -> list[Node]:
    """The stack's nodes for the chosen task (resolved at launch: what the task sets on the controller
    depends on it, `sim_bridge.tasks.controller_overrides`, as in `mof sim`)."""
    task = LaunchConfiguration("task").perform(context)
    overrides: dict[str, dict[str, object]] = {
        "sim_bridge_node": {"task": task, "low_dim": LaunchConfiguration("low_dim")},
        "controller_node": controller_overrides(make_task(task)),
        "policy_node": {"policy": LaunchConfiguration("policy"), "task": task,
                        "checkpoint": LaunchConfiguration("checkpoint"), "device": LaunchConfiguration("device")},
    }
    return [Node(**node) for node in stack.launch_nodes(sim=SIM, config_dir=_config_dir(), overrides=overrides)]


def generate_launch_description() -> LaunchDescription:
    arguments = [
        DeclareLaunchArgument("task", default_value=DEFAULT_TASK, choices=list(TASKS),
                              description="the simulated task"),
        DeclareLaunchArgument("policy", default_value="learned", choices=list(POLICY_KINDS),
                              description="learned: run `checkpoint`; scripted: the task's scripted demonstrator"),
        DeclareLaunchArgument("checkpoint", default_value="", description="checkpoint directory written by `mof train`"),
        DeclareLaunchArgument("device", default_value="cpu", description="where the policy runs: cpu, cuda, cuda:0"),
        DeclareLaunchArgument("low_dim", default_value="false", choices=["true", "false"],
                              description="true: no cameras rendered (a policy that reads no images)"),
    ]
    dds = [SetEnvironmentVariable(var, EnvironmentVariable(var, default_value=str(_config_dir() / PROFILE_FILE)))
           for var in PROFILE_ENV_VARS]
    return LaunchDescription([*arguments, *dds, OpaqueFunction(function=_nodes)])
