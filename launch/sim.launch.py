"""``ros2 launch mof_ros sim.launch.py task:=serving``: the simulated stack (sim + controller + policy).

The nodes, their executables and their parameter files come from `mof_ros.stack`, the same
table `mof sim` starts (a test parses this file with `ast` and checks that it selects the same
nodes). In simulation every node but the simulator runs on the simulator's /clock
(``use_sim_time``), and the parameter files include the simulation overrides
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
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.substitutions import EnvironmentVariable, LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription
from mof_ros import stack
from mof_ros.dds_profile import PROFILE_ENV_VARS, PROFILE_FILE

#: the nodes this launch starts: the whole stack, in start order (as `mof sim`).
SELECTED = [n for n in stack.NODES]
SIM = True


def generate_launch_description() -> LaunchDescription:
    config = Path(get_package_share_directory(stack.PACKAGE)) / "config"
    arguments = [
        DeclareLaunchArgument("task", default_value="lift_tray", choices=["lift_tray", "serving", "pouring"],
                              description="the simulated task"),
        DeclareLaunchArgument("policy", default_value="learned", choices=["learned", "scripted"],
                              description="learned: run `checkpoint`; scripted: the task's scripted demonstrator"),
        DeclareLaunchArgument("checkpoint", default_value="", description="checkpoint directory written by `mof train`"),
        DeclareLaunchArgument("device", default_value="cpu", description="where the policy runs: cpu, cuda, cuda:0"),
        DeclareLaunchArgument("low_dim", default_value="false", choices=["true", "false"],
                              description="true: no cameras rendered (a policy that reads no images)"),
    ]
    task = LaunchConfiguration("task")
    overrides: dict[str, dict[str, object]] = {
        "sim_bridge_node": {"task": task, "low_dim": LaunchConfiguration("low_dim")},
        "policy_node": {"policy": LaunchConfiguration("policy"), "task": task,
                        "checkpoint": LaunchConfiguration("checkpoint"), "device": LaunchConfiguration("device")},
    }
    dds = [SetEnvironmentVariable(var, EnvironmentVariable(var, default_value=str(config / PROFILE_FILE)))
           for var in PROFILE_ENV_VARS]
    nodes = [
        Node(
            package=stack.PACKAGE,
            executable=n.name,
            name=n.name,
            output="screen",
            parameters=[
                *[str(path) for path in n.params_paths(sim=SIM, config_dir=config)],
                {"use_sim_time": SIM and n.sim_time},
                overrides.get(n.name, {}),
            ],
        )
        for n in SELECTED
    ]
    return LaunchDescription([*arguments, *dds, *nodes])
