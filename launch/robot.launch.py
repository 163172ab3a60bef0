"""``ros2 launch mof_ros robot.launch.py checkpoint:=/path/to/ckpt``: controller + policy on a robot.

The nodes come from `mof_ros.stack` (`stack.launch_nodes`: those marked ``on_robot``, everything
but the simulator), with their parameter files from share/mof_ros/config/ and without the
simulation overrides; they run on the system clock. Every topic the two nodes use is a launch argument (default: the
stack's name) and remapped, so a robot driver with other topic names needs no code change, e.g.
``joint_states:=/rby1/joint_states odom:=/rby1/odom``. The camera images are named by the
policy's ``camera_topic_template`` (``{camera}`` is replaced by each camera the checkpoint reads),
also a launch argument.
"""

from __future__ import annotations

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription
from mof_ros import stack

SIM = False
#: launch argument -> the topic (or service) it remaps, for every name the two nodes use.
TOPICS = {
    "joint_states": "/joint_states",
    "odom": "/odom",
    "left_wrench": "/left_ee/wrench",
    "right_wrench": "/right_ee/wrench",
    "action_chunk": "/mof/action_chunk",
    "router_weights": "/mof/router_weights",
    "object_poses": "/mof/object_poses",
    "joint_command": "/wbc/joint_command",
    "controller_status": "/wbc/status",
    "reset_guard": "/wbc/reset_guard",
    "policy_reset": "/mof/reset",
}


def generate_launch_description() -> LaunchDescription:
    config = Path(get_package_share_directory(stack.PACKAGE)) / "config"
    arguments = [
        DeclareLaunchArgument("checkpoint", default_value="", description="checkpoint directory written by `mof train`"),
        DeclareLaunchArgument("device", default_value="cpu", description="where the policy runs: cpu, cuda, cuda:0"),
        DeclareLaunchArgument("camera_topic_template", default_value="/camera/{camera}/image_raw",
                              description="image topic of each camera the policy reads ({camera}: its name)"),
        *[DeclareLaunchArgument(arg, default_value=topic, description=f"name of {topic} on this robot")
          for arg, topic in TOPICS.items()],
    ]
    remappings = [(topic, LaunchConfiguration(arg)) for arg, topic in TOPICS.items()]
    overrides: dict[str, dict[str, object]] = {
        "policy_node": {"checkpoint": LaunchConfiguration("checkpoint"), "device": LaunchConfiguration("device"),
                        "camera_topic_template": LaunchConfiguration("camera_topic_template")},
    }
    nodes = [Node(**node, remappings=remappings)
             for node in stack.launch_nodes(sim=SIM, config_dir=config, overrides=overrides)]
    return LaunchDescription([*arguments, *nodes])
