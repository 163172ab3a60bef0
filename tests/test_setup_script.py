"""scripts/setup: stops with a clear message when a system tool is missing, does nothing on a
second run, and rebuilds a half-built install/ instead of trusting it."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SETUP = REPO_ROOT / "scripts" / "setup"


def path_without(tool: str, bin_dir: Path) -> str:
    """A PATH that holds every executable of the current PATH except `tool`."""
    bin_dir.mkdir()
    for d in os.environ["PATH"].split(os.pathsep):
        if not os.path.isdir(d):
            continue
        for name in os.listdir(d):
            src = os.path.join(d, name)
            if name != tool and os.access(src, os.X_OK) and not (bin_dir / name).exists():
                (bin_dir / name).symlink_to(src)
    return str(bin_dir)


@pytest.mark.parametrize("tool", ["cmake", "g++"])
def test_missing_system_tool_is_named_with_its_install_command(tool: str, tmp_path: Path) -> None:
    before = sorted(p.name for p in REPO_ROOT.iterdir())
    env = dict(os.environ, PATH=path_without(tool, tmp_path / "bin"))
    out = subprocess.run(["bash", str(SETUP)], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode != 0
    assert f"'{tool}' is not installed" in out.stderr
    assert f"apt-get install {tool}" in out.stderr
    assert sorted(p.name for p in REPO_ROOT.iterdir()) == before  # stopped before changing anything


def test_second_run_changes_nothing() -> None:
    out = subprocess.run(["bash", str(SETUP)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "dependencies up to date" in out.stdout
    assert "install/ up to date" in out.stdout


def test_half_built_install_is_rebuilt() -> None:
    generated = REPO_ROOT / "install" / "mof_msgs" / "lib" / "python3.11" / "site-packages" / "mof_msgs" / "msg" / "_action_chunk.py"
    assert generated.exists()
    generated.unlink()  # what an interrupted build leaves: the stamp is there, the module is not
    out = subprocess.run(["bash", str(SETUP)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "building mof_msgs and mof_ros" in out.stdout
    assert generated.exists()
