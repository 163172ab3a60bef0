"""The in-process ROS side of `mof sim`: service calls into the stack, and what it counts while it runs.

`SimClient` joins the run's ROS domain on sim time with one node that

- calls the stack's services (``/sim/reset_episode``, ``/sim/task_success``, ``/mof/reset``,
  ``/wbc/reset_guard``) and sets the sim's ``seed`` parameter,
- records the run to MCAP (`mof_ros.recorder`) when given a path,
- counts chunks (``/mof/action_chunk``), guard latches (``/wbc/status`` transitions into mode
  ``latched``: a status stream that stays latched counts once) and the peak wrist force
  (max over ``/{left,right}_ee/wrench`` of the force norm ‖f‖₂), overall and since `mark`.

It spins its own executor loop on a thread (``spin_once`` until `close`): `close` stops the
loop, waits for it, and only then destroys the node, so no callback can run on a destroyed
entity (rclpy's executors do not wait for in-flight callbacks in ``shutdown``, and an entity used
after its destruction leaves "The following exception was never retrieved: cannot use
Destroyable because destruction was requested" on stderr).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SIM_NODE = "sim_bridge_node"
SIM_RESET_SERVICE = "/sim/reset_episode"
SIM_SUCCESS_SERVICE = "/sim/task_success"
POLICY_RESET_SERVICE = "/mof/reset"
GUARD_RESET_SERVICE = "/wbc/reset_guard"
SERVICES = (SIM_RESET_SERVICE, SIM_SUCCESS_SERVICE, POLICY_RESET_SERVICE, GUARD_RESET_SERVICE)
CHUNK_TOPIC = "/mof/action_chunk"
STATUS_TOPIC = "/wbc/status"
WRENCH_TOPICS = ("/left_ee/wrench", "/right_ee/wrench")
LATCHED = "latched"


@dataclass
class RunCounters:
    """What the client counted (over the run, or since the last `SimClient.mark`)."""

    chunks: int = 0
    guard_latches: int = 0
    peak_wrist_force_n: float = 0.0


class SimClient:
    """See the module doc. ``domain_id``: the run's ROS domain; ``mcap_path``: None records nothing."""

    def __init__(self, domain_id: int, mcap_path: Path | None) -> None:
        import rclpy
        from geometry_msgs.msg import WrenchStamped
        from mof_msgs.msg import ActionChunk, ControllerStatus
        from rcl_interfaces.srv import SetParameters
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter
        from std_srvs.srv import Trigger

        from mof_ros.recorder import DEFAULT_TOPICS, McapRecorder, TopicRecorder

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(
            "mof_sim_supervisor", context=self.context,
            parameter_overrides=[Parameter("use_sim_time", Parameter.Type.BOOL, True)],
        )
        self.recorder = McapRecorder(mcap_path, DEFAULT_TOPICS) if mcap_path is not None else None
        self.topic_recorder = TopicRecorder(self.node, self.recorder) if self.recorder is not None else None
        self._lock = threading.Lock()
        self.total = RunCounters()
        self.since_mark = RunCounters()
        self._latched = False
        self.node.create_subscription(ActionChunk, CHUNK_TOPIC, self._on_chunk, 10)
        self.node.create_subscription(ControllerStatus, STATUS_TOPIC, self._on_status, 100)
        for topic in WRENCH_TOPICS:
            self.node.create_subscription(WrenchStamped, topic, self._on_wrench, 100)
        self._set_params = self.node.create_client(SetParameters, f"/{SIM_NODE}/set_parameters")
        self.clients = {name: self.node.create_client(Trigger, name) for name in SERVICES}
        self._trigger = Trigger
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._spin = threading.Thread(target=self._spin_loop, name="mof-sim-client", daemon=True)
        self._spin.start()

    # ----------------------------------------------------------------------------- counting
    def _spin_loop(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def _on_chunk(self, _msg: Any) -> None:
        with self._lock:
            self.total.chunks += 1
            self.since_mark.chunks += 1

    def _on_status(self, msg: Any) -> None:
        latched = msg.mode == LATCHED
        with self._lock:
            if latched and not self._latched:
                self.total.guard_latches += 1
                self.since_mark.guard_latches += 1
            self._latched = latched

    def _on_wrench(self, msg: Any) -> None:
        f = msg.wrench.force
        norm = math.sqrt(f.x * f.x + f.y * f.y + f.z * f.z)
        if not math.isfinite(norm):
            return
        with self._lock:
            self.total.peak_wrist_force_n = max(self.total.peak_wrist_force_n, norm)
            self.since_mark.peak_wrist_force_n = max(self.since_mark.peak_wrist_force_n, norm)

    def mark(self) -> RunCounters:
        """The counters since the previous mark (then restarted from zero)."""
        with self._lock:
            out, self.since_mark = self.since_mark, RunCounters()
            return out

    def counters(self) -> RunCounters:
        with self._lock:
            return RunCounters(**vars(self.total))

    @property
    def chunks(self) -> int:
        with self._lock:
            return self.total.chunks

    # ------------------------------------------------------------------------------- calls
    def now_ns(self) -> int:
        return int(self.node.get_clock().now().nanoseconds)

    def wait_for_services(self, timeout: float, alive: Callable[[], None]) -> None:
        deadline = time.monotonic() + timeout
        for name, client in self.clients.items():
            while not client.wait_for_service(timeout_sec=0.5):
                alive()
                if time.monotonic() > deadline:
                    raise TimeoutError(f"service {name} did not appear within {timeout:.0f} s")

    def _wait(self, client: Any, future: Any, name: str, timeout: float) -> Any:
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                client.remove_pending_request(future)  # a server that went away will never answer it
                future.cancel()
                raise TimeoutError(f"service {name} did not answer within {timeout:.0f} s")
            time.sleep(0.01)
        return future.result()

    def call(self, name: str, timeout: float = 30.0) -> tuple[bool, str]:
        """Call a std_srvs/Trigger service of the stack; (success, message)."""
        client = self.clients[name]
        result = self._wait(client, client.call_async(self._trigger.Request()), name, timeout)
        return bool(result.success), str(result.message)

    def set_sim_seed(self, seed: int, timeout: float = 30.0) -> None:
        """Set the sim's ``seed`` parameter (the next reset uses it)."""
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        if not self._set_params.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"/{SIM_NODE}/set_parameters is not available")
        request = SetParameters.Request(parameters=[Parameter(
            name="seed", value=ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=int(seed)))])
        result = self._wait(self._set_params, self._set_params.call_async(request), "set_parameters", timeout)
        if not result.results or not result.results[0].successful:
            raise RuntimeError(f"the sim refused seed {seed}: {result.results[0].reason if result.results else ''}")

    def close(self) -> None:
        """Stop the spin loop, then destroy the node and close the recording (see module doc)."""
        self._stop.set()
        self._spin.join(timeout=10.0)
        if self.topic_recorder is not None:
            self.topic_recorder.destroy()
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown(timeout_sec=0)
        self.context.try_shutdown()
        if self.recorder is not None:
            self.recorder.close()
