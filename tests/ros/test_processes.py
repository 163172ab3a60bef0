"""mof_ros.processes: private domain ids are exclusive, and children are stopped by PID."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from mof_ros.processes import held_domain_id, stop_process


def test_a_held_domain_is_not_handed_out_twice(tmp_path: Path) -> None:
    with held_domain_id([42, 43], lock_dir=tmp_path) as first:
        with held_domain_id([42, 43], lock_dir=tmp_path) as second:
            assert {first, second} == {42, 43}
            with pytest.raises(RuntimeError, match="no free ROS_DOMAIN_ID"):
                with held_domain_id([42, 43], lock_dir=tmp_path):
                    pass
    with held_domain_id([42], lock_dir=tmp_path) as again:  # released on exit
        assert again == 42


def test_stop_process_interrupts_then_kills(tmp_path: Path) -> None:
    polite = subprocess.Popen([sys.executable, "-c", "import time\ntry:\n time.sleep(60)\nexcept KeyboardInterrupt:\n raise SystemExit(0)"])
    stubborn = subprocess.Popen([sys.executable, "-c", "import signal, time, sys\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\nprint('ready', flush=True)\ntime.sleep(60)"],
                                stdout=subprocess.PIPE, text=True)
    try:
        assert stubborn.stdout is not None and stubborn.stdout.readline().strip() == "ready"
        import time

        time.sleep(0.5)  # let the polite child reach its sleep
        assert stop_process(polite, timeout=10) == 0
        assert stop_process(stubborn, timeout=1) == -9  # ignored SIGINT: killed
    finally:
        for proc in (polite, stubborn):
            if proc.poll() is None:
                proc.kill()
