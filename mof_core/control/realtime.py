"""Real-time scheduling for the control thread: SCHED_FIFO at a chosen priority, where permitted.

A robot's control process runs its cycle under a real-time policy so that no ordinary process
can take the CPU from it mid-cycle (ros2_control's controller manager does the same). Under
Linux's SCHED_FIFO a runnable thread of priority p ∈ [1, 99] runs before every SCHED_OTHER
thread and keeps the CPU until it blocks or a higher priority wakes; the kernel's real-time
throttling (``kernel.sched_rt_runtime_us``, 95 % of each second by default) is what keeps a
runaway loop from freezing the machine. controller_node blocks in its executor between cycles,
so it uses a fraction of a core either way.

Measured on the 2-vCPU development VM (docs/controller.md, stop 22): `mof bench controller`'s
p99 / median was 1.40–1.80 in all nine runs under SCHED_FIFO against 1.41–2.13 at normal
priority, where three of seven invocations held p99 ≤ 2 × median in all their runs.

The policy is per thread on Linux (``sched_setscheduler(0, …)`` sets the calling thread), and
threads inherit it from the thread that creates them: call `request_realtime` from the thread
that runs the cycle, after the threads that must stay ordinary (DDS's) exist. Without the
privilege (CAP_SYS_NICE, or an ``rtprio`` limit in /etc/security/limits.conf) the request is
refused and the thread keeps its policy: the reason comes back as text, never as an exception,
so the controller runs on, at normal priority, and says why.
"""

from __future__ import annotations

import os

#: the priorities SCHED_FIFO accepts on Linux (0 here means "do not ask": normal scheduling)
MAX_PRIORITY = 99


def check_priority(priority: int) -> int:
    """``priority`` if it is an integer in [0, `MAX_PRIORITY`], else ValueError (a bool is not one)."""
    if isinstance(priority, bool) or not isinstance(priority, int) or not 0 <= priority <= MAX_PRIORITY:
        raise ValueError(f"realtime_priority must be an integer in [0, {MAX_PRIORITY}] (0: normal scheduling), got {priority!r}")
    return priority


def request_realtime(priority: int) -> str:
    """Put the calling thread under SCHED_FIFO at ``priority`` (1–99); 0 leaves it as it is.

    Returns "" when the thread runs under SCHED_FIFO at that priority now (or ``priority`` is 0),
    else why not, in one line (not Linux, or not permitted); the thread's policy is then
    unchanged. ValueError for a priority outside [0, 99]."""
    check_priority(priority)
    if priority == 0:
        return ""
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_FIFO is not available on this platform: running at normal priority"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        return (f"SCHED_FIFO not permitted at priority {priority} ({exc}): running at normal priority "
                "(grant CAP_SYS_NICE or an rtprio limit)")
    read_back = scheduling_policy()
    if read_back != ("SCHED_FIFO", priority):
        return f"SCHED_FIFO priority {priority} requested but the thread reads back {read_back}"
    return ""


def leave_realtime() -> None:
    """Return the calling thread to normal scheduling (SCHED_OTHER); a no-op where it already is."""
    if hasattr(os, "sched_setscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def scheduling_policy() -> tuple[str, int]:
    """The calling thread's policy name ("SCHED_OTHER", "SCHED_FIFO", …) and priority."""
    if not hasattr(os, "sched_getscheduler"):
        return ("unknown", 0)
    names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE") if hasattr(os, n)}
    return names.get(os.sched_getscheduler(0), "unknown"), os.sched_getparam(0).sched_priority
