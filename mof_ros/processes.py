"""Process plumbing shared by `mof sim` and the tests (pure Python, no rclpy).

- `held_domain_id`: a ROS_DOMAIN_ID that no other process on this machine holds, kept with a
  file lock for as long as the caller needs it, so concurrent runs (two `mof sim`, a test run
  beside a main job) never see each other's DDS traffic.
- `stop_process`: SIGINT (a node's clean stop), wait, then SIGKILL, by the child's own PID.
- Children that die with their supervisor, by two independent means, so that no node is left
  running (still publishing) when the supervisor is killed, SIGKILL included:

  1. `die_with_parent`: a ``preexec_fn`` that sets the kernel's parent-death signal
     (``prctl(PR_SET_PDEATHSIG, SIGTERM)``, Linux) in the child before it execs the node, so
     the kernel sends SIGTERM the moment the supervisor's thread that started it ends; rclpy
     handles SIGTERM like SIGINT (the node's own clean shutdown). It survives ``execve``.
  2. A watchdog pipe (`ParentPipe`, any POSIX system): the supervisor keeps the write end of a
     pipe, each child inherits the read end (its number in ``$MOF_PARENT_FD``); the write end
     closes whenever the supervisor process ends, however it ends, so the child's
     `watch_parent` thread reads end-of-file and stops its process (SIGTERM to itself, the
     clean stop). It also covers what the death signal misses: a supervisor whose starting
     thread ends while the process lives on is not dead, and a child that reset its death
     signal is still watched.

How long a child takes to go is bounded, not left to the machine's load: the watchdog arms a
hard exit ``WATCHDOG_GRACE_S`` after it sees the supervisor's death (`faulthandler`'s timer, a
C thread that needs no GIL: it prints every thread's stack, where the stop hung, then
``_exit(1)``), and a supervised node stopped by SIGTERM (both means send that; the supervisor's
orderly stop sends SIGINT) exits once its clean stop is done, without tearing the interpreter
down (`exit_without_teardown`, `mof_ros.runtime.run_node`): that teardown (the final garbage
collection over torch's and MuJoCo's objects, libtorch's static destructors) took 0.5-3.7 s on
a loaded 2-core machine, the clean stop of a spinning node itself <= 0.1 s (docs/loop.md). The
node does not wait for the pipe: the kernel sends the death signal when the supervisor's
starting thread ends, and closes the pipe only when its last thread has.
"""

from __future__ import annotations

import ctypes
import faulthandler
import fcntl
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any, NoReturn

DOMAIN_LOCK_DIR = Path(os.environ.get("MOF_DOMAIN_LOCK_DIR", "/tmp/mof-ros-domains"))


@contextmanager
def held_domain_id(candidates: Iterable[int], lock_dir: Path = DOMAIN_LOCK_DIR) -> Iterator[int]:
    """Yield a domain id from `candidates` (tried in random order) locked for this process."""
    lock_dir.mkdir(parents=True, exist_ok=True)
    order = list(candidates)
    random.shuffle(order)
    for domain in order:
        handle = open(lock_dir / f"{domain}.lock", "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        try:
            yield domain
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()
        return
    raise RuntimeError(f"no free ROS_DOMAIN_ID among {min(order)}..{max(order)}" if order else "no candidate domain ids")


def stop_process(proc: subprocess.Popen[Any], timeout: float = 10.0) -> int | None:
    """SIGINT, wait up to `timeout`, then SIGKILL. Returns the exit code."""
    if proc.poll() is None:
        with suppress(ProcessLookupError):
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    return proc.returncode


# ------------------------------------------------------------------- children die with their parent
#: prctl option number (linux/prctl.h).
_PR_SET_PDEATHSIG = 1
#: environment variable naming the child's read end of the watchdog pipe.
PARENT_FD_ENV = "MOF_PARENT_FD"
#: seconds a child's clean stop may take after its supervisor died before the watchdog ends the
#: process hard (``_exit(1)``). A spinning node stops in <= 0.1 s; a node still being built when
#: the supervisor dies (MuJoCo model, checkpoint, imports) finishes building first, 2.6 s measured
#: on a loaded 2-core machine. 3 s keeps "no node left 5 s after the supervisor's SIGKILL"
#: (issue 13) with room for the scheduler.
WATCHDOG_GRACE_S = 3.0


def die_with_parent(sig: signal.Signals = signal.SIGTERM) -> Callable[[], None] | None:
    """A ``preexec_fn`` for `subprocess.Popen` that makes the child get ``sig`` when its parent dies.

    Linux only (None elsewhere: the watchdog pipe still applies). The death signal fires when the
    *thread* that forked the child ends, so start children from a thread that lives as long as
    the supervisor (the main thread). If the parent died between fork and prctl, the child
    signals itself at once (``getppid()`` no longer names the parent).
    """
    if not sys.platform.startswith("linux"):
        return None
    prctl = ctypes.CDLL(None, use_errno=True).prctl  # looked up before fork: the child only calls it
    parent = os.getpid()
    signum = int(sig)

    def preexec() -> None:
        if prctl(_PR_SET_PDEATHSIG, signum, 0, 0, 0) != 0:
            os._exit(126)  # cannot promise to die with the parent: do not start at all
        if os.getppid() != parent:
            os.kill(os.getpid(), signum)

    return preexec


class ParentPipe:
    """The supervisor's side of the watchdog pipe (see module doc).

    ``child_env(env)`` adds ``$MOF_PARENT_FD``; ``pass_fds`` goes to `subprocess.Popen`. The
    write end stays open in this process only (``os.pipe`` fds are close-on-exec, and only the
    read end is passed), so the children read end-of-file exactly when this process ends or
    `close` is called.
    """

    def __init__(self) -> None:
        self.read_fd, self.write_fd = os.pipe()

    @property
    def pass_fds(self) -> tuple[int, ...]:
        return (self.read_fd,)

    def child_env(self, env: dict[str, str]) -> dict[str, str]:
        return {**env, PARENT_FD_ENV: str(self.read_fd)}

    def close(self) -> None:
        for fd in (self.write_fd, self.read_fd):
            with suppress(OSError):
                os.close(fd)


def watch_parent(
    fd: int | None = None, on_parent_gone: Callable[[], None] | None = None, grace_s: float = WATCHDOG_GRACE_S
) -> threading.Thread | None:
    """In a child: stop this process when the supervisor's end of the watchdog pipe closes.

    ``fd`` defaults to ``$MOF_PARENT_FD`` (removed from the environment, so grandchildren do not
    think they are watched); None when there is none (a node started by hand). On end-of-file
    it arms the hard exit (``grace_s`` later: every thread's stack to stderr, then exit status
    1, see module doc) and calls ``on_parent_gone`` (default: SIGTERM to this process, the
    node's clean shutdown).
    """
    if grace_s <= 0:
        raise ValueError(f"grace_s must be > 0 s, got {grace_s}")
    if fd is None:
        value = os.environ.pop(PARENT_FD_ENV, "")
        if not value:
            return None
        try:
            fd = int(value)
            os.fstat(fd)
        except (ValueError, OSError):
            print(f"mof: ignoring {PARENT_FD_ENV}={value!r}: not an open file descriptor", file=sys.stderr, flush=True)
            return None
    watched = fd

    def stop() -> None:
        os.kill(os.getpid(), signal.SIGTERM)

    def run() -> None:
        while True:
            try:
                data = os.read(watched, 1)
            except InterruptedError:
                continue
            except OSError:
                data = b""
            if not data:
                break
        print(f"mof: the supervisor of pid {os.getpid()} is gone: stopping (hard exit in {grace_s:g} s if the "
              "stop hangs)", file=sys.stderr, flush=True)
        try:  # armed before the stop starts: a C timer, so it fires even while Python code holds the GIL
            faulthandler.dump_traceback_later(grace_s, exit=True)
            armed = True
        except (AttributeError, OSError, RuntimeError, ValueError):  # no stderr with a file descriptor
            armed = False
        (on_parent_gone or stop)()
        if not armed:
            time.sleep(grace_s)
            os._exit(1)

    thread = threading.Thread(target=run, name="mof-parent-watchdog", daemon=True)
    thread.start()
    return thread


def exit_without_teardown(code: int) -> NoReturn:
    """Flush stdout and stderr and end the process now (``os._exit``: no atexit handlers, no teardown).

    For a supervised child whose clean stop is done after a SIGTERM (see module doc); anything
    else exits the ordinary way.
    """
    for stream in (sys.stdout, sys.stderr):
        with suppress(Exception):
            stream.flush()
    os._exit(code)


def process_alive(pid: int) -> bool:
    """Whether ``pid`` names a live process (a zombie counts as gone: it runs nothing)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    with suppress(OSError):
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    return True
