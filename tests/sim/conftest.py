"""Shared simulated environments (compiling the RB-Y1 with its ~800 meshes takes a moment)."""

from __future__ import annotations

import pytest

from sim_bridge.model import SimModelConfig
from sim_bridge.sim_env import SimEnv


@pytest.fixture(scope="session")
def lowdim_envs() -> dict[str, SimEnv]:
    """One low-dimensional SimEnv per task, created on first use."""
    return {}


@pytest.fixture
def make_env(lowdim_envs):  # type: ignore[no-untyped-def]
    def make(task: str) -> SimEnv:
        if task not in lowdim_envs:
            lowdim_envs[task] = SimEnv(task, SimModelConfig(cameras=()))
        return lowdim_envs[task]

    return make
