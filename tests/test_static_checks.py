"""The static checks the project's pyproject configures: ruff (lint) and mypy (types), clean.

Run as tests so that CI (and `scripts/run-tests`) fails on a new lint or type error, with the
tools' own output in the failure message."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ["mof_core", "sim_bridge", "mof_ros"]


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True, timeout=600)


def test_ruff_is_clean() -> None:
    r = _run("ruff", "check", *PACKAGES, "tests")
    assert r.returncode == 0, r.stdout + r.stderr


def test_mypy_is_clean() -> None:
    # the configuration (pyproject [tool.mypy]) checks untyped defs and unused ignores
    r = _run("mypy", *PACKAGES)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Success: no issues found" in r.stdout
