"""Shared test fixtures.

ROS 2 safety on these machines: DDS discovery must never leave loopback. Every test process
gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST here, and every test that starts ROS gets a
ROS_DOMAIN_ID of its own through `ros_env` (a domain is held with a file lock for the length of
the test, so two pytest processes, or two developers' test runs, never share one).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from mof_ros.processes import held_domain_id

REPO_ROOT = Path(__file__).resolve().parents[1]
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", "77")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


@pytest.fixture
def ros_domain_id() -> Iterator[int]:
    """A ROS_DOMAIN_ID nobody else on this machine is using for the length of the test."""
    with held_domain_id(range(20, 100)) as domain:
        yield domain


@pytest.fixture
def ros_env(ros_domain_id: int) -> dict[str, str]:
    """Environment for a child process that uses ROS 2: loopback discovery, own domain.

    The test process must itself run inside `scripts/env.sh` (the test command does that) so the
    child inherits the venv, install/setup.bash and LD_LIBRARY_PATH.
    """
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(ros_domain_id)
    env["PYTHONUNBUFFERED"] = "1"
    # a node that dies of a signal (one policy_node SIGSEGV after SIGINT in one CI run, not seen
    # again in 30 reruns) prints every thread's Python stack into its log, which the tests show
    env["PYTHONFAULTHANDLER"] = "1"
    return env
