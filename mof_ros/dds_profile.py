"""The loopback-only Fast DDS profile of the mof stack, and the environment that selects it.

``config/fastdds_localhost.xml`` (installed to ``share/mof_ros/config/``) whitelists 127.0.0.1 for
UDP, disables multicast and keeps shared memory (see the comments in the file). Fast DDS reads it
at participant creation from ``FASTRTPS_DEFAULT_PROFILES_FILE`` (Fast DDS 2.x, ROS 2 Jazzy) or
``FASTDDS_DEFAULT_PROFILES_FILE`` (Fast DDS 3.x); both are set, and a profile a user exported
already is kept (theirs wins: it may be a deliberate network setup).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

PROFILE_FILE = "fastdds_localhost.xml"
PROFILE_ENV_VARS: tuple[str, ...] = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
_REPO_CONFIG = Path(__file__).resolve().parents[1] / "config"


def loopback_profile() -> Path:
    """Path of the profile: the source tree's config/ (a checkout), else the installed share/."""
    source = _REPO_CONFIG / PROFILE_FILE
    if source.is_file():
        return source
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    try:
        installed = Path(get_package_share_directory("mof_ros")) / "config" / PROFILE_FILE
    except PackageNotFoundError:
        raise FileNotFoundError(f"{PROFILE_FILE} is neither in {_REPO_CONFIG} nor installed (run scripts/setup)") from None
    if not installed.is_file():
        raise FileNotFoundError(f"{installed} is missing (run scripts/setup)")
    return installed


def with_loopback_profile(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """``env`` (default: this process's) with the profile selected unless one is set already."""
    out = dict(os.environ if env is None else env)
    chosen = next((out[v] for v in PROFILE_ENV_VARS if out.get(v)), None) or str(loopback_profile())
    for var in PROFILE_ENV_VARS:
        out.setdefault(var, chosen)
        if not out[var]:
            out[var] = chosen
    return out


__all__ = ["PROFILE_ENV_VARS", "PROFILE_FILE", "loopback_profile", "with_loopback_profile"]
