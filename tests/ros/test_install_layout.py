"""The colcon install/ has what `ros2 run mof_ros <exe>` and `from mof_msgs.msg import ...` need
on a real Jazzy install: ament index entries, lib/mof_ros/<executable>, share/<pkg>/package.xml."""

from __future__ import annotations

import os
import subprocess
import xml.etree.ElementTree as ET

import pytest

from tests.ros.rosutil import INSTALL_LIB, REPO_ROOT

INSTALL = REPO_ROOT / "install"
EXECUTABLES = ("policy_node", "controller_node", "sim_bridge_node", "mof")


def fresh_shell_env() -> dict[str, str]:
    """The environment of a new login shell: nothing of the venv, install/ or the ROS wheels'
    bootstrap (which re-executes Python once with the library path, guarded by a variable)."""
    dropped = ("PATH", "AMENT_PREFIX_PATH", "PYTHONPATH", "LD_LIBRARY_PATH", "VIRTUAL_ENV",
               "_ROS_WHEELS_BOOTSTRAP_COMPLETE", "COLCON_PREFIX_PATH", "CMAKE_PREFIX_PATH")
    env = {k: v for k, v in os.environ.items() if k not in dropped}
    env["PATH"] = "/usr/local/bin:/usr/bin:/bin"
    return env


def test_ament_index_lists_both_packages() -> None:
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    for pkg in ("mof_ros", "mof_msgs"):
        marker = INSTALL / pkg / "share" / "ament_index" / "resource_index" / "packages" / pkg
        assert marker.is_file(), f"ament index marker missing: {marker}"
        assert os.path.realpath(get_package_prefix(pkg)) == os.path.realpath(INSTALL / pkg)
        share = get_package_share_directory(pkg)
        root = ET.parse(os.path.join(share, "package.xml")).getroot()
        assert root.findtext("name") == pkg


def test_mof_ros_is_ament_python_and_depends_on_mof_msgs() -> None:
    root = ET.parse(INSTALL / "mof_ros" / "share" / "mof_ros" / "package.xml").getroot()
    assert root.find("export/build_type").text == "ament_python"
    assert "mof_msgs" in {e.text for e in root.findall("exec_depend")}
    assert (INSTALL / "mof_msgs" / "share" / "mof_msgs" / "msg" / "ActionChunk.msg").is_file()


@pytest.mark.parametrize("exe", EXECUTABLES)
def test_executables_where_ros2_run_looks(exe: str) -> None:
    # ros2 run resolves get_package_prefix(pkg) + "/lib/" + pkg + "/" + exe.
    from ament_index_python.packages import get_package_prefix

    path = os.path.join(get_package_prefix("mof_ros"), "lib", "mof_ros", exe)
    assert os.path.isfile(path) and os.access(path, os.X_OK), path
    assert os.path.realpath(os.path.dirname(path)) == os.path.realpath(INSTALL_LIB)
    with open(path) as f:
        first = f.readline()
    assert first.startswith("#!") and "python" in first, first


@pytest.mark.parametrize("exe", EXECUTABLES)
def test_console_scripts_on_path_after_sourcing(exe: str) -> None:
    # The README promise: activating the venv and sourcing install/setup.bash is all a user needs.
    script = f"source .venv/bin/activate && source install/setup.bash && command -v {exe}"
    env = fresh_shell_env()
    out = subprocess.run(["bash", "-c", script], cwd=REPO_ROOT, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert os.path.realpath(out.stdout.strip()) == os.path.realpath(INSTALL_LIB / exe)


def test_messages_import_in_a_fresh_shell() -> None:
    script = (
        "source .venv/bin/activate && source install/setup.bash && python -c '"
        "from mof_msgs.msg import ActionChunk, RouterWeights, ControllerStatus; "
        "import rclpy; m = ActionChunk(); m.actions = [1.5, 2.5]; print(list(m.actions), m.dt, RouterWeights().mode == \"\")'"
    )
    env = fresh_shell_env()
    out = subprocess.run(["bash", "-c", script], cwd=REPO_ROOT, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[-2] == "[1.5, 2.5] 0.0 True"


def test_mof_cli_lists_subcommands() -> None:
    out = subprocess.run([str(INSTALL_LIB / "mof"), "--help"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    for sub in ("demos", "train", "eval", "sim", "bench"):
        assert sub in out.stdout
