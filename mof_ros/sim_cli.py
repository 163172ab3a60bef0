"""`mof sim`: the whole loop in simulation, the main job.

    mof sim --task T [--checkpoint CKPT | --policy scripted] --episodes N [--json] [--out DIR]

starts ``sim_bridge_node``, ``controller_node`` and ``policy_node`` as three separate processes on
sim time (the sim publishes /clock) and runs N episodes against them from this process:

- `mof_ros.stack`: the nodes, their executables and parameter files (shared with the launch files);
  `mof_ros.sim_config`: the run's configuration and node command lines;
- `mof_ros.supervisor`: the node processes, which die with this process (death signal and
  watchdog pipe) and are stopped in order by their PIDs however the run ends;
- `mof_ros.sim_client`: the ROS side in this process (service calls, the MCAP recording, chunk /
  guard-latch / wrist-force counts); `mof_ros.episodes`: the episode loop;
- `mof_ros.recording_plot`: ``DIR/router_weights.png``, the router weights over task progress
  read back from the recording (the paper's Fig. 4).

It prints the successes (``--json``: ``{"task", "episodes", "successes", "success_rate",
"guard_latches", "peak_wrist_force_n", ...}``). The checkpoint defaults to the one README
command 1 (scripts/main-job) writes for the task; ``--policy scripted`` runs the task's scripted
demonstrator in policy_node instead (no checkpoint: the loop's upper bound).

ROS domain: ``--domain-id`` if given, else an exported ``ROS_DOMAIN_ID`` (so ``ros2 topic echo``
in another shell with the same domain sees the run), else, or with ``--private-domain``, a free
one from 100..199 held with a file lock for the run. Every child gets
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mof_ros.episodes import EpisodeResult, run_episodes
from mof_ros.processes import DOMAIN_LOCK_DIR, held_domain_id
from mof_ros.recording_plot import router_plot_from_mcap
from mof_ros.sim_config import (
    DEFAULT_TASK,
    POLICY_KINDS,
    REPO_ROOT,
    TIME_LIMIT_FACTOR,
    SimRunConfig,
    checkpoint_cameras,
    node_commands,
    resolve_checkpoint,
    task_time_limit,
)
from mof_ros.supervisor import NodeProcesses

#: where `--private-domain` (or an unset ROS_DOMAIN_ID) picks a domain.
PRIVATE_DOMAINS = range(100, 200)


@dataclass
class SimRunResult:
    """The run's result (``--json``). ``guard_latches`` and ``peak_wrist_force_n`` are over the whole
    run (start-up included; each episode's own are in ``per_episode``)."""

    task: str
    episodes: int
    successes: int
    success_rate: float
    guard_latches: int
    peak_wrist_force_n: float
    policy: str
    checkpoint: str | None
    mcap: str | None
    router_plot: str | None
    ros_domain_id: int
    per_episode: list[EpisodeResult] = field(default_factory=list)
    chunks: int = 0
    wall_time_s: float = 0.0
    real_time_factor: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@contextmanager
def run_domain(requested: int | None, private: bool, environ: Mapping[str, str],
               say: Callable[[str], None], lock_dir: Path = DOMAIN_LOCK_DIR) -> Iterator[int]:
    """The run's ROS domain (see module doc), locked for the run where the lock is free."""
    if requested is None and not private:
        exported = environ.get("ROS_DOMAIN_ID", "").strip()
        if exported:
            if not exported.isdigit():
                raise ValueError(f"ROS_DOMAIN_ID={exported!r} is not a domain id (0..232)")
            requested = int(exported)
    if requested is None:
        with held_domain_id(PRIVATE_DOMAINS, lock_dir) as domain:
            yield domain
        return
    if not 0 <= requested <= 232:
        raise ValueError(f"ROS domain id {requested} is outside 0..232")
    with ExitStack() as locks:
        try:
            locks.enter_context(held_domain_id([requested], lock_dir))
        except RuntimeError:  # held by another run (or a test): say so, but honour the request
            say(f"warning: another run holds ROS domain {requested}; its topics and this run's will mix "
                "(use --private-domain for a domain of its own)")
        yield requested


def run_sim(cfg: SimRunConfig, domain_id: int | None = None, progress: Callable[[str], None] | None = None,
            private_domain: bool = False) -> SimRunResult:
    """Run the whole loop (see module doc) and return its result."""
    from mof_ros.sim_client import SimClient

    say = progress or (lambda s: print(f"mof sim: {s}", file=sys.stderr, flush=True))
    time_limit = cfg.episode_time or TIME_LIMIT_FACTOR * task_time_limit(cfg.task)
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    mcap_path = cfg.out_dir / "run.mcap" if cfg.record else None
    wall_start = time.monotonic()
    with run_domain(domain_id, private_domain, os.environ, say) as domain:
        from mof_ros.dds_profile import PROFILE_ENV_VARS, with_loopback_profile

        env = with_loopback_profile(os.environ)  # DDS sockets on 127.0.0.1 only (docs/loop.md)
        env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1")
        env.setdefault("MUJOCO_GL", "osmesa")
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # this process's own DDS too
        os.environ.update({var: env[var] for var in PROFILE_ENV_VARS})
        nodes = NodeProcesses(node_commands(cfg), env, cfg.out_dir / "logs", cwd=REPO_ROOT)
        client: SimClient | None = None
        try:
            nodes.start()
            say(f"started {', '.join(f'{n} (pid {p})' for n, p in nodes.pids().items())} on ROS domain {domain}; "
                f"logs in {nodes.log_dir}")
            client = SimClient(domain, mcap_path)
            client.wait_for_services(cfg.startup_timeout, nodes.check_alive)
            results = run_episodes(client, cfg.episodes, time_limit, nodes.check_alive, say, first_seed=cfg.seed)
            counters = client.counters()
        finally:
            if client is not None:
                client.close()
            nodes.stop()
    wall = time.monotonic() - wall_start
    sim_seconds = sum(r.sim_duration for r in results)
    episode_wall = sum(r.wall_duration for r in results)
    successes = sum(r.success for r in results)
    png = None
    if mcap_path is not None:
        png = router_plot_from_mcap(mcap_path, cfg.out_dir / "router_weights.png", title=f"MoF router, {cfg.task}")
    return SimRunResult(
        task=cfg.task, episodes=len(results), successes=successes, success_rate=successes / len(results),
        guard_latches=counters.guard_latches, peak_wrist_force_n=counters.peak_wrist_force_n, policy=cfg.policy,
        checkpoint=str(cfg.checkpoint) if cfg.checkpoint is not None else None,
        mcap=str(mcap_path) if mcap_path else None, router_plot=str(png) if png else None, ros_domain_id=domain,
        per_episode=results, chunks=counters.chunks, wall_time_s=wall,
        real_time_factor=sim_seconds / episode_wall if episode_wall > 0 else 0.0,
    )


# ----------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default=DEFAULT_TASK, help=f"sim task (default {DEFAULT_TASK})")
    parser.add_argument("--policy", choices=POLICY_KINDS, default="learned",
                        help="learned: a trained checkpoint (default); scripted: the task's scripted demonstrator "
                             "(no checkpoint, the loop's upper bound)")
    parser.add_argument("--checkpoint", default=None,
                        help="checkpoint dir (default: the one scripts/main-job wrote for the task, or the shipped one)")
    parser.add_argument("--episodes", type=int, default=3, help="episodes to run (default 3)")
    parser.add_argument("--json", action="store_true", help="print one JSON object with the result")
    parser.add_argument("--out", default=None, help="output dir for run.mcap, router_weights.png, logs "
                        "(default runs/sim/<task>-<time>)")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the first episode, then +1 (default: the first held-out evaluation seed, "
                        "1000000, as `mof rollout`: the two evaluate the same episodes)")
    parser.add_argument("--episode-time", type=float, default=0.0, help="sim seconds per episode (0: twice the task's scripted-demo length)")
    parser.add_argument("--replan-period", type=float, default=1.6, help="sim seconds between chunks (default 1.6)")
    parser.add_argument("--device", default="cpu", help="policy device: cpu or cuda")
    parser.add_argument("--policy-threads", type=int, default=1, help="torch threads of the policy node")
    parser.add_argument("--domain-id", type=int, default=None,
                        help="ROS_DOMAIN_ID of the run (default: the exported ROS_DOMAIN_ID, else a free private one)")
    parser.add_argument("--private-domain", action="store_true",
                        help="pick a free ROS domain in 100..199 (locked for the run) even when ROS_DOMAIN_ID is set")
    parser.add_argument("--no-record", action="store_true", help="do not write the MCAP file (and no plot)")


def _stop_on_sigterm() -> None:
    """SIGTERM (e.g. `kill`) unwinds like Ctrl-C, so the nodes are stopped in order, not only by their death signal."""
    def handler(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, handler)


def run(args: argparse.Namespace) -> int:
    try:
        import mof_msgs.msg  # noqa: F401  (built by colcon into install/)
        import rclpy  # noqa: F401
    except ImportError as exc:
        print(f"mof sim: the ROS 2 environment is not set up ({exc}); run `source scripts/env.sh` "
              "(after scripts/setup)", file=sys.stderr)
        return 2
    if args.domain_id is not None and args.private_domain:
        print("mof sim: give --domain-id or --private-domain, not both", file=sys.stderr)
        return 2
    checkpoint: Path | None = None
    cameras: tuple[str, ...] = ()
    if args.policy == "scripted":
        if args.checkpoint:
            print("mof sim: --policy scripted takes no --checkpoint", file=sys.stderr)
            return 2
    else:
        try:
            checkpoint = resolve_checkpoint(args.task, args.checkpoint)
        except FileNotFoundError as exc:
            print(f"mof sim: {exc}", file=sys.stderr)
            return 2
    out = Path(args.out) if args.out else REPO_ROOT / "runs" / "sim" / f"{args.task}-{time.strftime('%Y%m%d-%H%M%S')}"
    _stop_on_sigterm()
    try:
        if checkpoint is not None:
            cameras = checkpoint_cameras(checkpoint)
        from sim_bridge.tasks import EVAL_SEEDS

        # explicit seeds: the sim's own next-seed counter has already spent 1000000 on its boot reset
        seed = args.seed if args.seed is not None else EVAL_SEEDS.start
        cfg = SimRunConfig(task=args.task, checkpoint=checkpoint, episodes=args.episodes, out_dir=out, seed=seed,
                           episode_time=args.episode_time, device=args.device, replan_period=args.replan_period,
                           record=not args.no_record, policy_threads=args.policy_threads, cameras=cameras,
                           policy=args.policy)
        result = run_sim(cfg, domain_id=args.domain_id, private_domain=args.private_domain)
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
              f"{result.guard_latches} guard latches, peak wrist force {result.peak_wrist_force_n:.1f} N, "
              f"{result.chunks} chunks, real-time factor {result.real_time_factor:.2f} (ROS domain {result.ros_domain_id})")
        print(f"recording: {result.mcap}")
        print(f"router plot: {result.router_plot}")
        print(f"node logs: {cfg.out_dir / 'logs'}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:  # `python -m mof_ros.sim_cli`
    parser = argparse.ArgumentParser(prog="mof sim", description=(__doc__ or "").splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
