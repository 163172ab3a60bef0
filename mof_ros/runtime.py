"""Process entry helpers shared by every node executable.

Jazzy's signal handler shuts the context down on Ctrl-C / SIGINT and SIGTERM, then calls the
Python handler it found; `spin` returns (or raises `rclpy.executors.ExternalShutdownException`)
and a node's `main()` treats that as a clean stop: destroy the node, shut the context down once,
exit 0. `run_node` installs a SIGINT handler that only records the signal, so no
`KeyboardInterrupt` lands in the middle of a callback or of the cleanup.
A node started by a supervisor with a watchdog pipe (`mof_ros.processes.watch_parent`) sends
itself SIGTERM when the supervisor dies (the kernel's death signal is SIGTERM too), and so takes
the same clean stop; a supervised node stopped by SIGTERM then exits at once, without the
interpreter's teardown (it took seconds; the supervisor's own orderly stop is SIGINT and exits the
ordinary way), and a stop that hangs is ended by the watchdog's hard exit (`mof_ros.processes`).
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from rclpy.node import Node


def run_node(
    make_node: Callable[[], Node],
    args: Sequence[str] | None = None,
) -> int:
    """Init rclpy, build the node, spin it until shutdown, and clean up.

    Returns the process exit code: 0 on a signal-initiated stop (also one that comes while the node
    is being built), 1 when the node could not be built (its constructor raised: a bad parameter,
    a missing checkpoint), with the reason logged.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.impl.implementation_singleton import rclpy_implementation

    from mof_ros.parameters import ParameterError, check_params_files
    from mof_ros.processes import exit_without_teardown, watch_parent

    argv = list(sys.argv if args is None else args)
    exe = argv[0].rsplit("/", 1)[-1] if argv else "node"
    # started by a supervisor (`mof sim`): stop (SIGTERM, the clean stop below) when it dies
    watch = watch_parent()
    terminated = threading.Event()
    if watch is not None:  # before rclpy.init: rclpy's SIGTERM handler (the clean stop) calls the one it finds
        signal.signal(signal.SIGTERM, lambda _signum, _frame: terminated.set())
    # SIGINT the same way: rclpy's handler shuts the context down and then calls this one, which
    # only records it, so spin returns at the top of its loop. Python's default handler instead
    # raised KeyboardInterrupt in the main thread at whatever bytecode it was running, inside a
    # callback or rclpy's executor, and a stop should not cut a callback or the cleanup in half.
    interrupted = threading.Event()
    signal.signal(signal.SIGINT, lambda _signum, _frame: interrupted.set())
    try:  # a missing or malformed --params-file: one line, not rcl's RCLError traceback
        check_params_files(argv)
        rclpy.init(args=argv)
    except ParameterError as exc:
        print(f"[{exe}] {exc}", file=sys.stderr, flush=True)
        return 2
    except rclpy_implementation.RCLError as exc:  # another argument rcl refuses
        print(f"[{exe}] bad ROS arguments: {str(exc).splitlines()[0]}", file=sys.stderr, flush=True)
        return 2
    node = None
    executor = None
    code = 0
    try:
        node = make_node()
        # a signal came while the node was being built (or a SIGTERM before rclpy's handler was in place)
        if not rclpy.ok() or terminated.is_set() or interrupted.is_set():
            raise ExternalShutdownException()
        # one thread for every node (controller_node's module doc says why not rclpy's multi-threaded one)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    except Exception as exc:
        if rclpy.ok():  # constructor or callback failure: report it, exit non-zero
            name = node.get_name() if node is not None else "node"
            print(f"[{name}] fatal: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
            code = 1
        else:  # a signal shut the context down while the node was being built: a stop, not a failure
            code = 0
    finally:
        if executor is not None:
            try:
                executor.shutdown(timeout_sec=0)
            except Exception:  # an executor already shut down, or a context gone: nothing left to stop
                pass
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    if terminated.is_set():  # supervised and told to go (its supervisor died): stopped cleanly, now go at once
        try:  # close the ROS log file (~/.ros/log): the exit below skips its flush at process exit
            rclpy_implementation.rclpy_logging_fini()
        except Exception:  # logging was never configured, or is already closed: nothing to flush
            pass
        exit_without_teardown(code)
    return code

