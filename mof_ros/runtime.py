"""Process entry helpers shared by every node executable.

Jazzy raises `rclpy.executors.ExternalShutdownException` from `spin` when the context is shut
down by a signal handler (Ctrl-C / SIGINT, SIGTERM); a node's `main()` must treat that, and
`KeyboardInterrupt`, as a clean stop: destroy the node, shut the context down once, exit 0.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from rclpy.executors import Executor
    from rclpy.node import Node


def run_node(
    make_node: Callable[[], Node],
    args: Sequence[str] | None = None,
    executor_factory: Callable[[], Executor] | None = None,
) -> int:
    """Init rclpy, build the node, spin it until shutdown, and clean up.

    Returns the process exit code: 0 on a signal-initiated stop, 1 when the node could not be
    built (its constructor raised: a bad parameter, a missing checkpoint), with the reason logged.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    rclpy.init(args=list(sys.argv if args is None else args))
    node = None
    code = 0
    try:
        node = make_node()
        executor = executor_factory() if executor_factory is not None else SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    except Exception as exc:  # constructor or callback failure: report it, exit non-zero
        name = node.get_name() if node is not None else "node"
        print(f"[{name}] fatal: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        code = 1
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code
