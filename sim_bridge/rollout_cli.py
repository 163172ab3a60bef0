"""`mof rollout`: closed-loop evaluation in one process per worker, on held-out seeds.

    mof rollout CHECKPOINT --task lift_tray --episodes 20 [--seed 1000000] [--workers 2] --json
    mof rollout --policy scripted --task serving --episodes 20 --json

Each episode runs `sim_bridge.closed_loop.ClosedLoop`: the simulator, the whole-body controller
(100 Hz, the parameter files `mof sim` gives controller_node) and the policy in lockstep on sim
time — a checkpoint through `PolicyRunner` as policy_node runs it (``CHECKPOINT``: a checkpoint
or run directory), or the task's scripted policy (``--policy scripted``, the loop's upper bound).
Sim time advances by the measured inference latency while a chunk is planned, by a fixed
``--latency S`` (reproducible: a loaded machine's wall-clock latency is not the policy's), or by
zero with ``--zero-latency``. Episode i uses seed ``--seed + i``; every seed must lie in the held-out range
`sim_bridge.tasks.EVAL_SEEDS` (``mof demos`` refuses that range, so no evaluated initial state is
in a dataset).

``--workers W`` runs W processes (multiprocessing spawn, one torch thread each). ``--json``
prints one object: ``successes``, ``episodes``, ``success_rate``, ``success_rate_se`` (binomial
standard error √(p(1−p)/n)), ``guard_latches``, ``peak_wrist_force_n`` (max over the episodes),
``real_time_factor`` (sim seconds per wall second of one worker: Σ sim / Σ episode wall time),
``cpu_real_time_factor`` (Σ sim / Σ the worker's CPU time: what a quiet core would give),
``per_episode`` [{seed, success, guard_latched, peak_wrist_force_n, base_travel_m, …}].
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

SCRIPTED = "scripted"
CHECKPOINT = "checkpoint"


@dataclass(frozen=True)
class RolloutSpec:
    """What every worker builds (picklable: it crosses the spawn boundary)."""

    task: str
    policy: str = CHECKPOINT
    checkpoint: str | None = None
    zero_latency: bool = False
    #: a fixed inference latency (s) instead of the measured one (a loaded machine's wall-clock
    #: latency is not the policy's: reproducible evaluations fix it)
    fixed_latency_s: float | None = None
    replan_period: float = 1.6
    episode_time: float | None = None
    device: str = "cpu"
    #: transport delays of the three-process loop (`ClosedLoopConfig.state_delay_s`, ``command_delay_s``)
    state_delay_s: float = 0.0
    command_delay_s: float = 0.0
    #: ``section.key=value`` overrides of the controller's parameter files (`ControllerConfig.with_overrides`)
    controller_overrides: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.policy not in (CHECKPOINT, SCRIPTED):
            raise ValueError(f"policy must be {CHECKPOINT!r} or {SCRIPTED!r}, got {self.policy!r}")
        if self.policy == CHECKPOINT and not self.checkpoint:
            raise ValueError("a checkpoint (or run) directory is needed unless --policy scripted")
        if self.fixed_latency_s is not None:
            if not (math.isfinite(self.fixed_latency_s) and self.fixed_latency_s >= 0):
                raise ValueError(f"--latency must be a number of seconds >= 0, got {self.fixed_latency_s!r}")
            if self.zero_latency:
                raise ValueError("give either --latency S or --zero-latency, not both")
        for flag, value in (("--state-delay", self.state_delay_s), ("--command-delay", self.command_delay_s)):
            if not (math.isfinite(value) and 0 <= value <= 1.0):
                raise ValueError(f"{flag} must be in [0, 1] s, got {value!r}")


def build_controller_config(spec: RolloutSpec) -> Any:
    """`mof sim`'s controller configuration for the task, with the spec's overrides."""
    from sim_bridge.closed_loop import sim_controller_config

    return sim_controller_config(spec.task).with_overrides(spec.controller_overrides)


def build_loop(spec: RolloutSpec) -> Any:
    """The `ClosedLoop` a worker runs its episodes with."""
    from sim_bridge.closed_loop import ClosedLoop, ClosedLoopConfig, LearnedPolicy

    policy: Any
    if spec.policy == SCRIPTED:
        from sim_bridge.scripted_policy import ScriptedPolicy

        policy = ScriptedPolicy(spec.task)
    else:
        assert spec.checkpoint is not None
        policy = LearnedPolicy.from_checkpoint(spec.checkpoint, spec.device, spec.replan_period)
    config = ClosedLoopConfig(replan_period=spec.replan_period, zero_latency=spec.zero_latency,
                              fixed_latency_s=spec.fixed_latency_s, episode_time=spec.episode_time,
                              state_delay_s=spec.state_delay_s, command_delay_s=spec.command_delay_s)  # fmt: skip
    return ClosedLoop(spec.task, policy, config, controller_config=build_controller_config(spec))


_LOOP: Any = None


def _init_worker(spec: RolloutSpec) -> None:
    global _LOOP
    import torch

    torch.set_num_threads(1)
    _LOOP = build_loop(spec)


def _run_seed(seed: int) -> dict[str, Any]:
    return dict(_LOOP.run_episode(seed).to_dict())


def run_episodes(
    spec: RolloutSpec,
    seeds: Sequence[int],
    workers: int = 1,
    progress: bool = True,
    on_result: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Per-episode result dicts (`EpisodeResult.to_dict`), in seed order."""
    from tqdm import tqdm

    from sim_bridge.seed_pool import map_seeds

    results: list[dict[str, Any]] = []
    bar = tqdm(total=len(seeds), desc=f"rollout {spec.task}", unit="ep", file=sys.stderr, disable=not progress)

    def collect(items: Iterable[dict[str, Any]]) -> None:
        for item in items:
            results.append(item)
            if on_result is not None:
                on_result(item)
            bar.update(1)
            bar.set_postfix(success=f"{sum(r['success'] for r in results)}/{len(results)}")

    collect(map_seeds(_init_worker, (spec,), _run_seed, seeds, workers, ordered=False))
    bar.close()
    return sorted(results, key=lambda r: r["seed"])


def summarize(per_episode: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Success rate with its binomial standard error, guard latches, peak force, speed."""
    n = len(per_episode)
    if n == 0:
        raise ValueError("no episodes to summarize")
    successes = sum(bool(r["success"]) for r in per_episode)
    p = successes / n
    sim_s = sum(r["duration_s"] for r in per_episode)
    wall_s = sum(r["wall_s"] for r in per_episode)
    cpu_s = sum(r.get("cpu_s", 0.0) for r in per_episode)
    return {
        "episodes": n,
        "successes": successes,
        "success_rate": p,
        "success_rate_se": math.sqrt(p * (1.0 - p) / n),
        "guard_latches": sum(bool(r["guard_latched"]) for r in per_episode),
        "peak_wrist_force_n": max(r["peak_wrist_force_n"] for r in per_episode),
        "real_time_factor": round(sim_s / wall_s, 3) if wall_s > 0 else None,
        "cpu_real_time_factor": round(sim_s / cpu_s, 3) if cpu_s > 0 else None,
        "sim_s": round(sim_s, 2),
        "mean_latency_s": round(sum(r["mean_latency_s"] for r in per_episode) / n, 5),
    }


def eval_seeds(start: int, episodes: int) -> list[int]:
    """Seeds start … start+episodes−1, refused (ValueError) unless all are held-out seeds."""
    from sim_bridge.tasks import EVAL_SEEDS, is_eval_seed

    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    seeds = [start + i for i in range(episodes)]
    if not all(is_eval_seed(s) for s in seeds):
        raise ValueError(
            f"seeds {seeds[0]}..{seeds[-1]} must lie in the held-out range {EVAL_SEEDS.start}..{EVAL_SEEDS.stop - 1}"
        )
    return seeds


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sim_bridge.tasks import EVAL_SEEDS, TASKS

    parser.add_argument("checkpoint", nargs="?", default=None, help="checkpoint or run directory (not with --policy scripted)")
    parser.add_argument("--task", required=True, choices=sorted(TASKS))
    parser.add_argument("--episodes", type=int, required=True)
    parser.add_argument("--seed", type=int, default=EVAL_SEEDS.start, help=f"first seed (default {EVAL_SEEDS.start})")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (one torch thread each)")
    parser.add_argument("--policy", choices=(CHECKPOINT, SCRIPTED), default=CHECKPOINT,
                        help="'scripted': the task's scripted policy instead of a checkpoint")  # fmt: skip
    parser.add_argument("--zero-latency", action="store_true", help="sim time does not advance during inference")
    parser.add_argument("--latency", type=float, default=None, metavar="S",
                        help="sim time advances by S seconds per chunk instead of the measured latency")  # fmt: skip
    parser.add_argument("--replan-period", type=float, default=1.6, help="sim seconds between chunks (default 1.6)")
    parser.add_argument("--episode-time", type=float, default=None, help="sim seconds per episode (default 2x the task's)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--state-delay", type=float, default=0.0, metavar="S",
                        help="the controller sees the state S seconds late (the ROS transport; default 0)")
    parser.add_argument("--command-delay", type=float, default=0.0, metavar="S",
                        help="the simulator applies each command S seconds late (default 0)")
    parser.add_argument("--controller-set", dest="controller_overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="override a controller parameter (e.g. ik.ee_gain=0.05)")
    parser.add_argument("--router-report", metavar="DIR", default=None,
                        help="a policy with a router: write the Fig. 4 plot of its weights over task progress "
                             "(DIR/router_TASK.png) and add its modulation amplitude to the output")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def spec_from_args(args: argparse.Namespace) -> RolloutSpec:
    """The spec of parsed `add_arguments` flags (ValueError on a bad combination or override)."""
    if args.policy == SCRIPTED and args.checkpoint:
        raise ValueError("give either a CHECKPOINT or --policy scripted, not both")
    spec = RolloutSpec(task=args.task, policy=args.policy, checkpoint=args.checkpoint,
                       zero_latency=args.zero_latency, fixed_latency_s=args.latency,
                       replan_period=args.replan_period,
                       episode_time=args.episode_time, device=args.device,
                       state_delay_s=args.state_delay, command_delay_s=args.command_delay,
                       controller_overrides=tuple(args.controller_overrides))  # fmt: skip
    build_controller_config(spec)  # a bad override fails here, before any worker starts
    return spec


def run(args: argparse.Namespace) -> int:
    try:
        spec = spec_from_args(args)
        seeds = eval_seeds(args.seed, args.episodes)
        if args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        if args.router_report is not None and spec.policy == SCRIPTED:
            raise ValueError("--router-report needs a checkpoint with a router, not --policy scripted")
    except ValueError as exc:
        print(f"mof rollout: {exc}", file=sys.stderr)
        return 2
    start = time.monotonic()
    try:
        per_episode = run_episodes(spec, seeds, args.workers, progress=True)
    except (FileNotFoundError, ValueError) as exc:
        print(f"mof rollout: {exc}", file=sys.stderr)
        return 2
    summary = {"task": args.task, "policy": args.checkpoint or SCRIPTED, **summarize(per_episode),
               "workers": args.workers, "wall_s": round(time.monotonic() - start, 2),
               "seeds": [seeds[0], seeds[-1]], "spec": asdict(spec), "per_episode": per_episode}  # fmt: skip
    if args.router_report is not None:
        # the Fig. 4 plot of the late-phase weights over task progress and the modulation
        # amplitude (10 progress bins; 0 for a router that ignores the task's phase)
        from mof_core.analysis.router_report import rollout_router_summary

        try:
            summary["router"] = rollout_router_summary(args.task, per_episode, args.router_report)
        except ValueError as exc:
            print(f"mof rollout: --router-report: {exc}", file=sys.stderr)
            return 2
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{args.task} ({summary['policy']}): {summary['successes']}/{summary['episodes']} successes "
              f"({100 * summary['success_rate']:.0f} ± {100 * summary['success_rate_se']:.0f} %), "
              f"{summary['guard_latches']} guard latches, peak wrist force {summary['peak_wrist_force_n']:.1f} N, "
              f"{summary['real_time_factor']}x real time per worker")  # fmt: skip
        if "router" in summary:
            print(f"router: modulation amplitude {summary['router']['amplitude']:.4f} over "
                  f"{summary['router']['episodes']} episodes, plot {summary['router']['plot']}")
    return 0
