"""mof_core.control.realtime: SCHED_FIFO for the calling thread where permitted, the reason where not.

Each request runs in a fresh interpreter, so the test process's own scheduling never changes.
Whether this machine grants SCHED_FIFO (root or CAP_SYS_NICE: granted; an ordinary user without
an rtprio limit: refused) decides which of the two outcomes is checked; both are properties
of the real system call, read back with ``sched_getscheduler``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from mof_core.control.config import ControllerConfig
from mof_core.control.realtime import check_priority, request_realtime

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling API")


def _in_fresh_process(code: str) -> dict[str, object]:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, check=True, timeout=60)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _fifo_permitted() -> bool:
    """Whether this machine lets a process take SCHED_FIFO (asked in a child, which then exits)."""
    probe = "import os\ntry:\n    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1)); print(1)\nexcept OSError:\n    print(0)"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout.strip() == "1"


def test_a_request_puts_the_thread_under_fifo_or_says_why_and_changes_nothing() -> None:
    result = _in_fresh_process("""
        import json, os, threading
        from mof_core.control.realtime import leave_realtime, request_realtime, scheduling_policy
        before = scheduling_policy()
        reason = request_realtime(7)
        after = scheduling_policy()
        # a thread started after the request inherits its policy
        seen = {}
        t = threading.Thread(target=lambda: seen.update(child=scheduling_policy())); t.start(); t.join()
        leave_realtime()
        print(json.dumps({"before": before, "reason": reason, "after": after, "child": seen["child"],
                          "left": scheduling_policy()}))
    """)
    assert result["before"] == ["SCHED_OTHER", 0]
    if _fifo_permitted():
        assert result["reason"] == ""
        assert result["after"] == ["SCHED_FIFO", 7]
        assert result["child"] == ["SCHED_FIFO", 7]
        assert result["left"] == ["SCHED_OTHER", 0]
    else:
        assert "SCHED_FIFO not permitted at priority 7" in str(result["reason"])
        assert result["after"] == ["SCHED_OTHER", 0]  # refused: unchanged


def test_only_the_calling_thread_changes() -> None:
    result = _in_fresh_process("""
        import json, threading
        from mof_core.control.realtime import request_realtime, scheduling_policy
        seen, go, done = {}, threading.Event(), threading.Event()
        def other():
            go.wait(); seen["other"] = scheduling_policy(); done.set()
        t = threading.Thread(target=other); t.start()   # exists before the request
        reason = request_realtime(5)
        go.set(); done.wait(); t.join()
        print(json.dumps({"reason": reason, "main": scheduling_policy(), "other": seen["other"]}))
    """)
    assert result["other"] == ["SCHED_OTHER", 0]
    if result["reason"] == "":
        assert result["main"] == ["SCHED_FIFO", 5]


def test_priority_zero_changes_nothing_and_the_range_is_checked() -> None:
    assert request_realtime(0) == ""  # in this process: 0 must not touch the scheduler
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    for bad in (-1, 100, 1.5, True, "10"):
        with pytest.raises(ValueError, match="realtime_priority"):
            check_priority(bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="realtime_priority"):
            request_realtime(bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="realtime_priority"):
            ControllerConfig(realtime_priority=bad)  # type: ignore[arg-type]
    assert ControllerConfig(realtime_priority=99).realtime_priority == 99
    assert ControllerConfig().realtime_priority == 0  # normal scheduling unless asked
