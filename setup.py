"""ament_python package `mof_ros`: holds the Python packages mof_core, mof_ros and sim_bridge.

`colcon build` installs the console scripts below into `lib/mof_ros/` (see setup.cfg), which is
where `ros2 run mof_ros <executable>` looks them up on a real ROS 2 Jazzy install, and registers
the package in the ament index (`share/ament_index/resource_index/packages/mof_ros`).
"""

from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "mof_ros"
#: Every file of the shipped robot model, relative to mof_core/ (package_data needs files, not folders).
_ROBOT_MODEL_FILES = sorted(
    str(path.relative_to("mof_core")) for path in Path("mof_core/assets/rby1a").rglob("*") if path.is_file()
)

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["mof_core", "mof_core.*", "mof_ros", "mof_ros.*", "sim_bridge", "sim_bridge.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.xml"))),
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py"))),
    ],
    # The RB-Y1 model (MJCF, meshes, licence) ships inside mof_core so an install finds it.
    package_data={
        "mof_core": ["configs/*.json", "py.typed", *_ROBOT_MODEL_FILES],
        "sim_bridge": ["py.typed"],
        "mof_ros": ["py.typed"],
    },
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="mof developers",
    maintainer_email="mof@example.org",
    description="Mixture of Frames Policy for bimanual mobile manipulation (ROS 2 Jazzy)",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "policy_node = mof_ros.policy_node:main",
            "controller_node = mof_ros.controller_node:main",
            "sim_bridge_node = sim_bridge.node:main",
            "mof = mof_core.cli:main",
        ],
    },
)
