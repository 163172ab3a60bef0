"""`mof sim`: the whole loop in simulation, the main job.

    mof sim --task T [--checkpoint CKPT] --episodes N [--json] [--out DIR]

starts ``sim_bridge_node``, ``controller_node`` and ``policy_node`` as three separate processes on
sim time (the sim publishes /clock), and a supervisor in this process that

1. records the run to ``DIR/run.mcap`` (`mof_ros.recorder`: chunks, router weights, controller
   status and commands, joint states, odometry, wrenches; an ``episode`` metadata record per
   episode with its seed, start/end sim time and success),
2. runs N episodes: reset the sim (``/sim/reset_episode``) to the next held-out evaluation seed
   (or ``--seed`` + i, set as the sim's ``seed`` parameter), reset the policy's observation
   history (``/mof/reset``) and the controller's guard (``/wbc/reset_guard``), then polls
   ``/sim/task_success`` until success or the task's time limit (sim seconds),
3. prints the successes (``--json``: ``{"task", "episodes", "successes", "success_rate", ...}``),
   and saves ``DIR/router_weights.png``: the router weights over task progress read back from
   the MCAP file (`mof_core.analysis.router_plot`, the paper's Fig. 4).

The checkpoint defaults to the one README command 1 (scripts/main-job) writes for the task.
Every child gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and one ROS_DOMAIN_ID held with a file
lock for the run, and is stopped by its own PID (SIGINT, then SIGKILL) however the run ends.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

from mof_ros.processes import held_domain_id, stop_process

REPO_ROOT = Path(__file__).resolve().parents[1]
INSTALL_LIB = REPO_ROOT / "install" / "mof_ros" / "lib" / "mof_ros"
CONFIG_DIR = REPO_ROOT / "config"
#: where README command 1 (scripts/main-job) leaves its checkpoint, per task.
MAIN_JOB_DIR = REPO_ROOT / "runs" / "main-job"
#: a small checkpoint shipped with the repository, per task (remade by scripts/main-job --ship).
SHIPPED_DIR = REPO_ROOT / "checkpoints"
DEFAULT_TASK = "lift_tray"

SIM_RESET_SERVICE = "/sim/reset_episode"
SIM_SUCCESS_SERVICE = "/sim/task_success"
SIM_NODE = "sim_bridge_node"
POLICY_RESET_SERVICE = "/mof/reset"
GUARD_RESET_SERVICE = "/wbc/reset_guard"
#: episode time limit = this x the task's scripted-demo length, unless --episode-time is given.
TIME_LIMIT_FACTOR = 2.0
NODE_NAMES = ("sim_bridge_node", "controller_node", "policy_node")


@dataclass(frozen=True)
class SimRunConfig:
    """What one `mof sim` run does (times in seconds; ``episode_time`` 0: the task's limit)."""

    task: str
    checkpoint: Path
    episodes: int
    out_dir: Path
    seed: int | None = None
    episode_time: float = 0.0
    startup_timeout: float = 120.0
    device: str = "cpu"
    replan_period: float = 1.6
    record: bool = True
    policy_threads: int = 1
    #: cameras the checkpoint uses (the sim renders only those; none: the low-dimensional sim).
    cameras: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.episode_time < 0:
            raise ValueError(f"--episode-time must be >= 0 s, got {self.episode_time}")
        if not self.replan_period > 0:
            raise ValueError(f"--replan-period must be > 0 s, got {self.replan_period}")


@dataclass
class EpisodeResult:
    index: int
    seed: int | None
    success: bool
    sim_duration: float
    start_ns: int
    end_ns: int
    chunks: int
    wall_duration: float = 0.0
    #: wall-clock (the recording's log time) start and end, ns since the epoch
    log_start_ns: int = 0
    log_end_ns: int = 0


@dataclass
class SimRunResult:
    task: str
    episodes: int
    successes: int
    success_rate: float
    checkpoint: str
    mcap: str | None
    router_plot: str | None
    per_episode: list[EpisodeResult] = field(default_factory=list)
    chunks: int = 0
    wall_time_s: float = 0.0
    real_time_factor: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


# ------------------------------------------------------------------------------------ helpers
def resolve_checkpoint(task: str, checkpoint: str | None) -> Path:
    """``checkpoint`` if given, else the main job's, else the shipped one; FileNotFoundError naming all."""
    if checkpoint:
        path = Path(checkpoint).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"checkpoint {path} does not exist")
        return path
    candidates = [MAIN_JOB_DIR / task / "checkpoint", SHIPPED_DIR / task]
    for path in candidates:
        if path.exists():
            return path
    raise FileNotFoundError(
        f"no checkpoint for task {task!r}: give --checkpoint, or run scripts/main-job (writes "
        f"{candidates[0]}), or ship one at {candidates[1]}"
    )


@contextmanager
def private_domain(requested: int | None) -> Iterator[int]:
    """A ROS_DOMAIN_ID held with a file lock (the tests' scheme), or the requested one."""
    if requested is not None:
        yield int(requested)
        return
    with held_domain_id(range(100, 200)) as domain:
        yield domain


def checkpoint_cameras(checkpoint: Path) -> tuple[str, ...]:
    """Cameras a checkpoint's policy reads (``images/<name>`` keys), from its config.json."""
    from mof_core.train.checkpoint import read_checkpoint_config

    _, config = read_checkpoint_config(checkpoint)
    cameras = config["run"]["policy"].get("vision", {}).get("cameras", [])
    return tuple(str(c["name"] if isinstance(c, dict) else c) for c in cameras)


def node_command(name: str) -> list[str]:
    """The executable `ros2 run mof_ros <name>` would start; the module's main() without an install."""
    path = INSTALL_LIB / name
    if path.exists():
        return [str(path)]
    module = {"policy_node": "mof_ros.policy_node", "controller_node": "mof_ros.controller_node",
              "sim_bridge_node": "sim_bridge.node"}[name]
    return [sys.executable, "-c", f"import sys; from {module} import main; sys.exit(main())"]


def _params_file(node: str) -> list[str]:
    path = CONFIG_DIR / f"{node}.yaml"
    return ["--params-file", str(path)] if path.is_file() else []


def child_commands(cfg: SimRunConfig) -> dict[str, list[str]]:
    """The three node command lines (sim time everywhere; the sim publishes /clock)."""
    sim = [*node_command("sim_bridge_node"), "--ros-args", *_params_file("sim_bridge"), "-p", f"task:={cfg.task}"]
    if cfg.cameras:
        sim += ["-p", "low_dim:=false", "-p", f"cameras:=[{','.join(repr(c) for c in cfg.cameras)}]"]
    else:
        sim += ["-p", "low_dim:=true"]  # the policy uses no images: no rendering
    controller = [*node_command("controller_node"), "--ros-args", *_params_file("controller"), *_params_file("controller_sim"),
                  "-p", "use_sim_time:=true"]
    policy = [*node_command("policy_node"), "--ros-args", *_params_file("policy"), "-p", "use_sim_time:=true",
              "-p", f"checkpoint:={cfg.checkpoint}", "-p", f"device:={cfg.device}",
              "-p", f"replan_period:={cfg.replan_period}", "-p", f"num_threads:={cfg.policy_threads}"]
    return {"sim_bridge_node": sim, "controller_node": controller, "policy_node": policy}


class Children:
    """The node processes of a run, each logging to ``log_dir/<name>.log``."""

    def __init__(self, commands: dict[str, list[str]], env: dict[str, str], log_dir: Path) -> None:
        self.commands = commands
        self.env = env
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: list[IO[bytes]] = []

    def start(self, names: Sequence[str] | None = None) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for name in names or list(self.commands):
            log = open(self.log_dir / f"{name}.log", "ab")
            self._logs.append(log)
            self.procs[name] = subprocess.Popen(self.commands[name], env=self.env, stdout=log,
                                                stderr=subprocess.STDOUT, cwd=REPO_ROOT)

    def restart(self, name: str) -> None:
        """Stop ``name`` (by its PID) and start it again, appending to its log."""
        stop_process(self.procs[name])
        self.start([name])

    def dead(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def log_tail(self, name: str, lines: int = 15) -> str:
        path = self.log_dir / f"{name}.log"
        text = path.read_text(errors="replace") if path.exists() else ""
        return "\n".join(text.splitlines()[-lines:])

    def stop(self) -> None:
        # policy first (no new chunks), then the controller (holds), then the sim
        for name in ("policy_node", "controller_node", "sim_bridge_node"):
            proc = self.procs.get(name)
            if proc is not None:
                stop_process(proc)
        for log in self._logs:
            log.close()


# --------------------------------------------------------------------------------- supervisor
class Supervisor:
    """The in-process ROS side of `mof sim`: recorder, service calls, chunk counting."""

    def __init__(self, domain_id: int, mcap_path: Path | None) -> None:
        import rclpy
        from mof_msgs.msg import ActionChunk
        from rclpy.context import Context
        from rclpy.executors import MultiThreadedExecutor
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
        self.chunks = 0
        self._chunk_lock = threading.Lock()
        self.node.create_subscription(ActionChunk, "/mof/action_chunk", self._on_chunk, 10)
        from rcl_interfaces.srv import SetParameters

        self._set_params = self.node.create_client(SetParameters, f"/{SIM_NODE}/set_parameters")
        self.clients = {
            name: self.node.create_client(Trigger, name)
            for name in (SIM_RESET_SERVICE, SIM_SUCCESS_SERVICE, POLICY_RESET_SERVICE, GUARD_RESET_SERVICE)
        }
        self._trigger = Trigger
        self.executor = MultiThreadedExecutor(num_threads=2, context=self.context)
        self.executor.add_node(self.node)
        self._spin = threading.Thread(target=self.executor.spin, name="mof-sim-supervisor", daemon=True)
        self._spin.start()

    def _on_chunk(self, _msg: Any) -> None:
        with self._chunk_lock:
            self.chunks += 1

    def now_ns(self) -> int:
        return self.node.get_clock().now().nanoseconds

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
                client.remove_pending_request(future)  # a restarted server will never answer it
                future.cancel()
                raise TimeoutError(f"service {name} did not answer within {timeout:.0f} s")
            time.sleep(0.01)
        return future.result()

    def call(self, name: str, timeout: float = 30.0) -> tuple[bool, str]:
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
        with suppress(Exception):
            self.executor.shutdown(timeout_sec=2.0)
        self._spin.join(timeout=5.0)  # no callback may run while the node is destroyed
        if self.topic_recorder is not None:
            self.topic_recorder.destroy()
        with suppress(Exception):
            self.node.destroy_node()
        self.context.try_shutdown()
        if self.recorder is not None:
            self.recorder.close()


def wait_sim_time(sup: Supervisor, until_ns: int, alive: Callable[[], None], wall_timeout: float) -> None:
    deadline = time.monotonic() + wall_timeout
    while sup.now_ns() < until_ns:
        alive()
        if time.monotonic() > deadline:
            raise TimeoutError("sim time stopped advancing (is sim_bridge_node running?)")
        time.sleep(0.05)


def run_episodes(cfg: SimRunConfig, sup: Supervisor, children: Children, time_limit: float,
                 progress: Callable[[str], None]) -> list[EpisodeResult]:
    def alive() -> None:
        dead = children.dead()
        if dead:
            name, code = next(iter(dead.items()))
            raise RuntimeError(f"{name} exited with code {code}:\n{children.log_tail(name)}")

    results: list[EpisodeResult] = []
    for i in range(cfg.episodes):
        if cfg.seed is not None:
            sup.set_sim_seed(cfg.seed + i)
        before_ns = sup.now_ns()
        ok, message = sup.call(SIM_RESET_SERVICE)
        if not ok:
            raise RuntimeError(f"{SIM_RESET_SERVICE} failed: {message}")
        seed = _seed_from(message)
        if _clock_jumped_back(sup, before_ns, alive):
            # The sim rewound its clock for the new episode. The controller keeps chunk and
            # odometry histories in sim time and refuses what looks older than them, so it
            # starts afresh (the policy node clears its history on a jump by itself).
            progress("sim time went back at the reset: restarting controller_node")
            children.restart("controller_node")
            _wait_for_service(sup, GUARD_RESET_SERVICE, alive, timeout=60.0)
        sup.call(POLICY_RESET_SERVICE)
        sup.call(GUARD_RESET_SERVICE)
        start_ns = sup.now_ns()
        log_start_ns = time.time_ns()
        wall_start = time.monotonic()
        chunks_before = sup.chunks
        success = False
        end_ns = start_ns
        # wall-clock guard: the sim runs near real time; allow it to be 10x slower before giving up
        wall_deadline = time.monotonic() + 10.0 * time_limit + 60.0
        while True:
            alive()
            now = sup.now_ns()
            ok, _ = sup.call(SIM_SUCCESS_SERVICE)
            if ok:
                success, end_ns = True, now
                break
            if now - start_ns >= time_limit * 1e9:
                end_ns = now
                break
            if time.monotonic() > wall_deadline:
                raise TimeoutError(f"episode {i} did not reach its time limit of {time_limit} s of sim time")
            wait_sim_time(sup, now + 250_000_000, alive, wall_timeout=60.0)
        result = EpisodeResult(i, seed, success, (end_ns - start_ns) / 1e9, start_ns, end_ns, sup.chunks - chunks_before,
                               time.monotonic() - wall_start, log_start_ns, time.time_ns())
        results.append(result)
        if sup.recorder is not None:
            sup.recorder.add_metadata("episode", {k: json.dumps(v) for k, v in asdict(result).items()})
        progress(f"episode {i + 1}/{cfg.episodes} (seed {seed}): {'success' if success else 'failure'} after "
                 f"{result.sim_duration:.1f} s sim time, {result.chunks} chunks")
    return results


def _clock_jumped_back(sup: Supervisor, before_ns: int, alive: Callable[[], None], timeout: float = 5.0) -> bool:
    """Whether sim time went back after a reset (waits for the first /clock after it)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        alive()
        now = sup.now_ns()
        if now < before_ns:
            return True
        if now > before_ns + 200_000_000:
            return False
        time.sleep(0.02)
    return False


def _wait_for_service(sup: Supervisor, name: str, alive: Callable[[], None], timeout: float) -> None:
    """Until a (re)started node answers ``name``."""
    deadline = time.monotonic() + timeout
    while True:
        alive()
        try:
            sup.call(name, timeout=2.0)
            return
        except TimeoutError:
            if time.monotonic() > deadline:
                raise
        time.sleep(0.2)


def _seed_from(message: str) -> int | None:
    """The seed the sim reports in its reset answer (``... seed 1000003 ...``), if any."""
    words = message.replace("=", " ").replace(":", " ").replace(",", " ").split()
    for a, b in itertools.pairwise(words):
        if a.lower() == "seed" and b.lstrip("-").isdigit():
            return int(b)
    return None


def router_episodes_from_mcap(mcap_path: Path) -> tuple[tuple[str, ...], list[Any]]:
    """The recorded late-phase router weights cut into the recorded episodes (metadata records).

    An episode holds the messages whose log time (wall clock, never rewound) lies in its
    ``log_start_ns..log_end_ns``; sim time restarts at every reset, so stamps of different
    episodes overlap and only order the chunks within one. Returns (expert names, one
    `RouterEpisode` per episode that has chunks); chunks planned between episodes belong to none.
    """
    import numpy as np

    from mof_core.analysis.router_plot import RouterEpisode
    from mof_ros.messages import router_weights_from_msg
    from mof_ros.recorder import read_messages, read_metadata

    stamps, logs, weights = [], [], []
    names: tuple[str, ...] = ()
    for _topic, log_ns, msg in read_messages(mcap_path, ["/mof/router_weights"]):
        data = router_weights_from_msg(msg)
        names = data.expert_names
        stamps.append(data.stamp_ns)
        logs.append(log_ns)
        weights.append(data.weights)
    if not stamps:
        return names, []
    stamps_a, logs_a, weights_a = np.asarray(stamps, dtype=np.int64), np.asarray(logs, dtype=np.int64), np.asarray(weights)
    episodes = []
    for meta in read_metadata(mcap_path, "episode"):
        lo, hi = int(json.loads(meta["log_start_ns"])), int(json.loads(meta["log_end_ns"]))
        sel = (logs_a >= lo) & (logs_a <= hi)
        if sel.any():
            episodes.append(RouterEpisode(stamps_a[sel], weights_a[sel]))
    return names, episodes


def router_plot_from_mcap(mcap_path: Path, png_path: Path, title: str) -> Path | None:
    """The Fig. 4 style PNG of a recorded run; None when it holds no router weights in an episode."""
    from mof_core.analysis.router_plot import plot_router_weights, router_trajectories

    names, episodes = router_episodes_from_mcap(mcap_path)
    if not episodes:
        return None
    plot_router_weights(router_trajectories(episodes, names), png_path, title=title)
    return png_path


def task_time_limit(task: str) -> float:
    """The task's own time limit (s of sim time) from sim_bridge's task registry."""
    from sim_bridge.tasks import TASKS

    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {sorted(TASKS)}")
    return float(TASKS[task].time_limit)


def run_sim(cfg: SimRunConfig, domain_id: int | None = None, progress: Callable[[str], None] | None = None) -> SimRunResult:
    """Run the whole loop (see module doc) and return its result."""
    say = progress or (lambda s: print(f"mof sim: {s}", file=sys.stderr, flush=True))
    # a learned policy replans and waits for inference: give it twice the scripted demo's length
    time_limit = cfg.episode_time or TIME_LIMIT_FACTOR * task_time_limit(cfg.task)
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    mcap_path = cfg.out_dir / "run.mcap" if cfg.record else None
    wall_start = time.monotonic()
    with private_domain(domain_id) as domain:
        env = dict(os.environ)
        env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1")
        env.setdefault("MUJOCO_GL", "osmesa")
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # the supervisor's own DDS too
        children = Children(child_commands(cfg), env, cfg.out_dir / "logs")
        sup: Supervisor | None = None
        try:
            children.start()
            say(f"started {', '.join(f'{n} (pid {p.pid})' for n, p in children.procs.items())} on ROS domain {domain}; "
                f"logs in {children.log_dir}")
            sup = Supervisor(domain, mcap_path)

            def alive() -> None:
                dead = children.dead()
                if dead:
                    name, code = next(iter(dead.items()))
                    raise RuntimeError(f"{name} exited with code {code}:\n{children.log_tail(name)}")

            sup.wait_for_services(cfg.startup_timeout, alive)
            results = run_episodes(cfg, sup, children, time_limit, say)
            sim_seconds = sum(r.sim_duration for r in results)
            chunks = sup.chunks
        finally:
            if sup is not None:
                sup.close()
            children.stop()
    wall = time.monotonic() - wall_start
    episode_wall = sum(r.wall_duration for r in results)
    successes = sum(r.success for r in results)
    png = None
    if mcap_path is not None:
        png = router_plot_from_mcap(mcap_path, cfg.out_dir / "router_weights.png", title=f"MoF router, {cfg.task}")
    return SimRunResult(
        task=cfg.task, episodes=len(results), successes=successes, success_rate=successes / len(results),
        checkpoint=str(cfg.checkpoint), mcap=str(mcap_path) if mcap_path else None,
        router_plot=str(png) if png else None, per_episode=results, chunks=chunks, wall_time_s=wall,
        real_time_factor=sim_seconds / episode_wall if episode_wall > 0 else 0.0,
    )


# ----------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default=DEFAULT_TASK, help=f"sim task (default {DEFAULT_TASK})")
    parser.add_argument("--checkpoint", default=None,
                        help="checkpoint dir (default: the one scripts/main-job wrote for the task, or the shipped one)")
    parser.add_argument("--episodes", type=int, default=3, help="episodes to run (default 3)")
    parser.add_argument("--json", action="store_true", help="print one JSON object with the result")
    parser.add_argument("--out", default=None, help="output dir for run.mcap, router_weights.png, logs "
                        "(default runs/sim/<task>-<time>)")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the first episode, then +1 (default: the sim's held-out evaluation range)")
    parser.add_argument("--episode-time", type=float, default=0.0, help="sim seconds per episode (0: twice the task's scripted-demo length)")
    parser.add_argument("--replan-period", type=float, default=1.6, help="sim seconds between chunks (default 1.6)")
    parser.add_argument("--device", default="cpu", help="policy device: cpu or cuda")
    parser.add_argument("--policy-threads", type=int, default=1, help="torch threads of the policy node")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: a free one, locked)")
    parser.add_argument("--no-record", action="store_true", help="do not write the MCAP file (and no plot)")


def run(args: argparse.Namespace) -> int:
    try:
        import mof_msgs.msg  # noqa: F401  (built by colcon into install/)
        import rclpy  # noqa: F401
    except ImportError as exc:
        print(f"mof sim: the ROS 2 environment is not set up ({exc}); run `source scripts/env.sh` "
              "(after scripts/setup)", file=sys.stderr)
        return 2
    try:
        checkpoint = resolve_checkpoint(args.task, args.checkpoint)
    except FileNotFoundError as exc:
        print(f"mof sim: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else REPO_ROOT / "runs" / "sim" / f"{args.task}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        cfg = SimRunConfig(task=args.task, checkpoint=checkpoint, episodes=args.episodes, out_dir=out, seed=args.seed,
                           episode_time=args.episode_time, device=args.device, replan_period=args.replan_period,
                           record=not args.no_record, policy_threads=args.policy_threads,
                           cameras=checkpoint_cameras(checkpoint))
        result = run_sim(cfg, domain_id=args.domain_id)
    except (ValueError, RuntimeError, TimeoutError, KeyError, FileNotFoundError) as exc:
        print(f"mof sim: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # the nodes were stopped by run_sim's cleanup
        print("mof sim: interrupted", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(result.to_json()))
    else:
        print(f"{result.task}: {result.successes}/{result.episodes} successes ({100 * result.success_rate:.0f} %), "
              f"{result.chunks} chunks, real-time factor {result.real_time_factor:.2f}")
        print(f"recording: {result.mcap}")
        print(f"router plot: {result.router_plot}")
        print(f"node logs: {cfg.out_dir / 'logs'}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:  # `python -m mof_ros.sim_cli`
    parser = argparse.ArgumentParser(prog="mof sim", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
