"""`mof train` / `mof eval` on a missing or broken input: exit code 2 and one line with the reason.

Real processes (`python -m mof_core.cli`), so what is checked is what a user sees on stderr: no
traceback, the path and what is wrong with it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from mof_core.action_space import ActionLayout
from mof_core.data.store import EpisodeStore

REPO = Path(__file__).resolve().parents[2]


def _mof(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mof_core.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=300)


def _one_line(out: subprocess.CompletedProcess[str]) -> str:
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == 2, (out.returncode, out.stderr[-3000:])
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr[-3000:]
    return lines[0]


@pytest.mark.parametrize("command", ["train", "eval"])
def test_missing_store_is_one_line(command: str, tmp_path: Path) -> None:
    store = tmp_path / "no_such_store.zarr"
    args = ["train", "tiny", "--data", str(store), "--out", str(tmp_path / "run")] if command == "train" \
        else ["eval", str(tmp_path / "no_such_checkpoint"), "--data", str(store)]
    line = _one_line(_mof(*args))
    assert line.startswith(f"mof {command}: ") and str(store) in line and "does not exist" in line
    assert not (tmp_path / "run").exists()  # nothing written


def test_eval_missing_checkpoint_is_one_line(tmp_path: Path) -> None:
    store = tmp_path / "s.zarr"
    EpisodeStore.create(store, ActionLayout.bimanual(), cameras=())
    line = _one_line(_mof("eval", str(tmp_path / "nowhere"), "--data", str(store)))
    assert line.startswith("mof eval: ") and "nowhere" in line and "does not exist" in line


def test_train_resume_from_a_broken_checkpoint_is_one_line(tmp_path: Path) -> None:
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "config.json").write_text("{ not json")
    store = tmp_path / "s.zarr"
    EpisodeStore.create(store, ActionLayout.bimanual(), cameras=())
    line = _one_line(_mof("train", "tiny", "--data", str(store), "--out", str(tmp_path / "run"), "--resume", str(ckpt)))
    assert line.startswith("mof train: ") and "not valid JSON" in line
