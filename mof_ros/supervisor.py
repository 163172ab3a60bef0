"""The node processes of a `mof sim` run: started so that they die with this process, stopped in order.

`NodeProcesses` starts each node command as its own process, logging to ``log_dir/<name>.log``,

- in one process group of its own (the first child's PID), so a Ctrl-C in the terminal reaches
  only the supervisor, which then stops the nodes in order (policy first, so no new chunk; then
  the controller, which holds; then the simulator) instead of all of them at once;
- with the parent-death signal and the watchdog pipe of `mof_ros.processes`, so that when the
  supervisor dies without cleaning up (SIGKILL, a crash) every node gets SIGTERM and runs its
  own clean shutdown.

Start it from the thread that lives as long as the run (the main thread): the kernel sends the
death signal when the starting thread ends.
"""

from __future__ import annotations

import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO

from mof_ros.processes import ParentPipe, die_with_parent, stop_process

#: the order in which `NodeProcesses.stop` stops a stack's nodes (the rest after, in reverse start order).
STOP_ORDER = ("policy_node", "controller_node", "sim_bridge_node")


class NodeProcesses:
    """Named node processes (see module doc). ``commands``: name -> argv, started in that order."""

    def __init__(self, commands: Mapping[str, Sequence[str]], env: Mapping[str, str], log_dir: Path,
                 cwd: Path | None = None) -> None:
        self.commands = {name: list(cmd) for name, cmd in commands.items()}
        self.env = dict(env)
        self.log_dir = log_dir
        self.cwd = cwd
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.pgid: int | None = None
        self._pipe: ParentPipe | None = None
        self._logs: list[IO[bytes]] = []

    def start(self) -> None:
        """Start every node (see module doc); stops those already started when one cannot start."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._pipe = ParentPipe()
        env = self._pipe.child_env(self.env)
        try:
            for name, cmd in self.commands.items():
                log = open(self.log_dir / f"{name}.log", "ab")
                self._logs.append(log)
                proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=self.cwd,
                                        pass_fds=self._pipe.pass_fds, preexec_fn=die_with_parent(),
                                        process_group=0 if self.pgid is None else self.pgid)
                self.procs[name] = proc
                if self.pgid is None:
                    self.pgid = proc.pid
        except BaseException:
            self.stop()
            raise

    def pids(self) -> dict[str, int]:
        return {name: proc.pid for name, proc in self.procs.items()}

    def dead(self) -> dict[str, int]:
        """The nodes that exited, with their exit codes."""
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def check_alive(self) -> None:
        """RuntimeError naming the first node that exited, with the tail of its log."""
        dead = self.dead()
        if dead:
            name, code = next(iter(dead.items()))
            raise RuntimeError(f"{name} exited with code {code}:\n{self.log_tail(name)}")

    def log_tail(self, name: str, lines: int = 15) -> str:
        path = self.log_dir / f"{name}.log"
        text = path.read_text(errors="replace") if path.exists() else ""
        return "\n".join(text.splitlines()[-lines:])

    def stop(self, timeout: float = 10.0) -> dict[str, int | None]:
        """Stop the nodes in `STOP_ORDER`, each by its PID (SIGINT, then SIGKILL); returns the exit codes."""
        order = [n for n in STOP_ORDER if n in self.procs] + [n for n in reversed(self.procs) if n not in STOP_ORDER]
        codes = {name: stop_process(self.procs[name], timeout=timeout) for name in order}
        if self._pipe is not None:
            self._pipe.close()
            self._pipe = None
        for log in self._logs:
            log.close()
        self._logs.clear()
        return codes
