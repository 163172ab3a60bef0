"""scripts/setup: stops with a clear message when a system tool is missing, does nothing on a
second run, and rebuilds a half-built install/ instead of trusting it.

Every run here works on a copy of the repository (its git-tracked and untracked, not ignored
files) in a temporary directory, never on the live checkout: a rebuild deletes install/, and a
user running a node from the live install/ while the tests run would lose it. The copy reuses the
live .venv read-only through a shadow venv (symlinks to it; only the files scripts/setup writes,
``bin/activate`` and ``COLCON_IGNORE``, are copies), and a test checks that the live install/ and
venv are left exactly as they were (holding /tmp/mof-setup.lock shared meanwhile, so a
legitimate rebuild of the live tree waits for the module instead of being taken for damage).
"""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
#: files of the live checkout whose identity (inode, size, mtime) the runs must not change
_WATCHED = ("install", ".venv/bin/activate", ".venv/COLCON_IGNORE", ".venv/.mof-requirements")


def _snapshot(root: Path) -> dict[str, tuple[int, int, int]]:
    out: dict[str, tuple[int, int, int]] = {}
    for name in _WATCHED:
        top = root / name
        paths = [top] if not top.is_dir() else [top, *sorted(top.rglob("*"))]
        for path in paths:
            st = path.lstat()
            out[str(path.relative_to(root))] = (st.st_ino, st.st_size, st.st_mtime_ns)
    return out


def _shadow_venv(live: Path, shadow: Path) -> None:
    """A venv at `shadow` that uses the live one's packages read-only (see the module docstring)."""
    shadow.mkdir()
    for entry in live.iterdir():
        if entry.name == "bin":
            (shadow / "bin").mkdir()
            for exe in entry.iterdir():
                if exe.name == "activate":
                    shutil.copy2(exe, shadow / "bin" / "activate")
                else:
                    (shadow / "bin" / exe.name).symlink_to(exe)
        elif entry.name in ("COLCON_IGNORE", ".mof-requirements", "pyvenv.cfg"):
            shutil.copy2(entry, shadow / entry.name)
        else:
            (shadow / entry.name).symlink_to(entry)


def copy_of_repository(dest: Path) -> Path:
    """The working tree's git-tracked and untracked (not ignored) files under `dest`, plus a shadow venv."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO_ROOT,
                            capture_output=True, check=True).stdout.decode().split("\0")
    for rel in filter(None, listed):
        src = REPO_ROOT / rel
        if src.is_file():  # a tracked file deleted in the working tree is left out, as in the tree
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    _shadow_venv(REPO_ROOT / ".venv", dest / ".venv")
    return dest


@pytest.fixture(scope="module")
def live_untouched() -> Iterator[None]:
    """Fails the module if the live install/ or venv changed while it ran.

    A rebuild of the live tree is only legitimate under ``flock /tmp/mof-setup.lock scripts/setup``
    (the project's rule for a shared tree); the module holds that lock shared, so such a rebuild
    waits until the copies are built and the comparison only sees what these tests did.
    """
    with open(os.environ.get("MOF_SETUP_LOCK", "/tmp/mof-setup.lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_SH)
        before = _snapshot(REPO_ROOT)
        yield
        after = _snapshot(REPO_ROOT)
    changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
    assert not changed, f"the tests changed the live checkout: {changed[:10]}"


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory, live_untouched: None) -> Path:
    return copy_of_repository(tmp_path_factory.mktemp("repo"))


def _without_live_install(env: dict[str, str]) -> dict[str, str]:
    """`env` without the live install/ on its search paths (the copy must build and find its own)."""
    live = str(REPO_ROOT / "install")
    out = {k: v for k, v in env.items() if k not in ("VIRTUAL_ENV", "AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH")}
    for var in ("PATH", "PYTHONPATH", "LD_LIBRARY_PATH", "CMAKE_PREFIX_PATH"):
        if var in out:
            out[var] = os.pathsep.join(p for p in out[var].split(os.pathsep) if p and not p.startswith(live))
    return out


def _setup(repo: Path, env: dict[str, str] | None = None, timeout: float = 900) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(repo / "scripts" / "setup")], env=_without_live_install(env or dict(os.environ)),
                          capture_output=True, text=True, timeout=timeout)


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
def test_missing_system_tool_is_named_with_its_install_command(tool: str, repo: Path, tmp_path: Path) -> None:
    before = sorted(p.name for p in repo.iterdir())
    env = dict(os.environ, PATH=path_without(tool, tmp_path / "bin"))
    out = _setup(repo, env=env, timeout=60)
    assert out.returncode != 0
    assert f"'{tool}' is not installed" in out.stderr
    assert f"apt-get install {tool}" in out.stderr
    assert sorted(p.name for p in repo.iterdir()) == before  # stopped before changing anything


@pytest.mark.slow
@pytest.mark.timeout(1800)  # a colcon build of the copy: 4-5 min on a loaded 2-core machine
def test_first_run_builds_and_second_run_changes_nothing(repo: Path) -> None:
    first = _setup(repo)
    assert first.returncode == 0, first.stderr
    assert "dependencies up to date" in first.stdout  # the shadow venv holds the live, current one
    assert (repo / "install" / "setup.bash").is_file()
    assert f"{repo}/install/mof_ros/lib/mof_ros" in (repo / ".venv" / "bin" / "activate").read_text()
    out = _setup(repo)
    assert out.returncode == 0, out.stderr
    assert "dependencies up to date" in out.stdout
    assert "install/ up to date" in out.stdout


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_half_built_install_is_rebuilt(repo: Path) -> None:
    generated = repo / "install" / "mof_msgs" / "lib" / "python3.11" / "site-packages" / "mof_msgs" / "msg" / "_action_chunk.py"
    if not generated.exists():  # run alone: build the copy first
        assert _setup(repo).returncode == 0
    assert generated.exists()
    generated.unlink()  # what an interrupted build leaves: the stamp is there, the module is not
    out = _setup(repo)
    assert out.returncode == 0, out.stderr
    assert "building mof_msgs and mof_ros" in out.stdout
    assert generated.exists()
