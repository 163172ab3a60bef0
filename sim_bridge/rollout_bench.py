"""`mof bench rollout`: where the CPU time of a `mof rollout` episode goes, per sim second.

    mof bench rollout CHECKPOINT --task lift_tray --episodes 4 --latency 0.25 --json
    mof bench rollout --policy scripted --task serving --episodes 2 --json

Runs `mof rollout`'s closed loop (`sim_bridge.rollout_cli.build_loop`: the same spec, flags and
held-out seeds) in this process, one torch thread, and charges every CPU second
(``time.process_time``) to the component that spent it. Timers nest and are exclusive: a
component's figure excludes the components it calls, so the figures add up to the episodes' CPU
time, the loop's own Python being what is left (``loop``):

* ``inference``: the policy's ``predict_action`` (observation encoding, every DDIM step of the
  experts, the frame maps and the fusion; a learned policy only);
* ``policy_plan``: the rest of the policy's ``plan`` (`PolicyRunner`'s aligned window, the output
  checks; for ``--policy scripted`` the whole scripted plan);
* ``policy_observe``: feeding the policy's runner (joint states, odometry, object poses, as
  policy_node is fed), the control cycles the next plan's window can reach;
* ``physics``: `SimEnv.step`, 10 ms of MuJoCo (5 steps of 2 ms) and the actuation of each step;
* ``controller``: `WholeBodyController.step`, the 100 Hz cycle (IK QP, chunk interpolation,
  guard);
* ``controller_inputs``: handing the controller the cycle's joint states, odometry and wrenches
  (`ClosedLoop._feed` without the sensors);
* ``wrench_sensors``: the wrist wrenches from the contacts (`HandWrench.compute_both`, both hands);
* ``observation``, ``success_check``: `SimEnv.observation` (at each plan) and the task's check
  (every 0.1 s of sim time);
* ``reset``: `SimEnv.reset` at each episode's start (the objects' randomization and 0.5 s of
  settling physics, which is not sim time of the episode).

Each is reported as CPU seconds, milliseconds per sim second and its share of the CPU time; the
real-time factors are Σ sim / Σ CPU (``cpu_real_time_factor``, what a quiet core gives) and
Σ sim / Σ wall (``real_time_factor``), as in `mof rollout`. The timers do not change what runs:
the per-episode results are those of `mof rollout` on the same seeds (tests). CPU time on a loaded
machine is inflated too (two cores share caches): the report records the load average; compare
figures taken at the same load, or interleaved.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict
from typing import Any

#: the components, in the order of the report (``loop``: the CPU time no timer claimed)
COMPONENTS = ("inference", "policy_plan", "policy_observe", "physics", "controller", "controller_inputs",
              "wrench_sensors", "observation", "success_check", "reset", "loop")  # fmt: skip


class ExclusiveTimers:
    """CPU seconds per label, each call's time minus the time of the timed calls inside it.

    ``wrap(fn, label)`` returns ``fn`` timed: t_excl(call) = t(call) − Σ t(timed calls it made),
    accumulated in ``seconds[label]``; so Σ_labels seconds = the CPU time spent inside any timed
    call, counted once.
    """

    def __init__(self, clock: Callable[[], float] = time.process_time) -> None:
        self.clock = clock
        self.seconds: dict[str, float] = {}
        self._inner: list[float] = []  # per open call: CPU time of the timed calls inside it

    def wrap(self, fn: Callable[..., Any], label: str) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            start = self.clock()
            self._inner.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = self.clock() - start
                inner = self._inner.pop()
                self.seconds[label] = self.seconds.get(label, 0.0) + elapsed - inner
                if self._inner:
                    self._inner[-1] += elapsed

        return timed


_MISSING = object()


@contextmanager
def timed_loop(loop: Any, timers: ExclusiveTimers) -> Iterator[None]:
    """Time ``loop``'s components (module doc) while inside; everything is restored on exit.

    Instance attributes shadow the methods of the loop, its SimEnv, its sensors and its policy;
    the controller is built per episode, so its class's ``step`` is wrapped for the duration."""
    from mof_core.control.controller import WholeBodyController

    env, policy = loop.env, loop.policy
    targets: list[tuple[Any, str, str]] = [
        (loop, "_feed", "controller_inputs"),
        (env, "step", "physics"),
        (env, "observation", "observation"),
        (env, "success", "success_check"),
        (env, "reset", "reset"),
        (env.wrench, "compute_both", "wrench_sensors"),
        (policy, "plan", "policy_plan"),
    ]
    if hasattr(policy, "observe"):
        targets.append((policy, "observe", "policy_observe"))
    model = getattr(getattr(policy, "runner", None), "policy", None)
    if model is not None and hasattr(model, "predict_action"):
        targets.append((model, "predict_action", "inference"))
    # (object, name, its own instance attribute before, if it had one)
    shadowed = [(obj, name, vars(obj).get(name, _MISSING)) for obj, name, _ in targets]
    original_step = WholeBodyController.step
    try:
        for obj, name, label in targets:
            object.__setattr__(obj, name, timers.wrap(getattr(obj, name), label))
        WholeBodyController.step = timers.wrap(original_step, "controller")  # type: ignore[method-assign]
        yield
    finally:
        WholeBodyController.step = original_step  # type: ignore[method-assign]
        for obj, name, own in reversed(shadowed):
            if own is _MISSING:
                object.__delattr__(obj, name)
            else:
                object.__setattr__(obj, name, own)


def breakdown(loop: Any, seeds: list[int], warmup: int = 0) -> dict[str, Any]:
    """Run ``loop`` on ``seeds`` (after ``warmup`` untimed episodes of the first seed) with the
    component timers: the report of the module doc, without the spec."""
    for _ in range(warmup):
        loop.run_episode(seeds[0])
    timers = ExclusiveTimers()
    per_episode = []
    with timed_loop(loop, timers):
        for seed in seeds:
            per_episode.append(loop.run_episode(seed).to_dict())
    sim_s = sum(r["duration_s"] for r in per_episode)
    cpu_s = sum(r["cpu_s"] for r in per_episode)
    wall_s = sum(r["wall_s"] for r in per_episode)
    seconds = dict(timers.seconds)
    seconds["loop"] = max(cpu_s - sum(seconds.values()), 0.0)
    components = {
        name: {"cpu_s": round(seconds[name], 3), "ms_per_sim_s": round(1000.0 * seconds[name] / sim_s, 2),
               "share": round(seconds[name] / cpu_s, 4) if cpu_s > 0 else None}
        for name in COMPONENTS if name in seconds
    }  # fmt: skip
    return {
        "episodes": len(per_episode),
        "successes": sum(bool(r["success"]) for r in per_episode),
        "sim_s": round(sim_s, 3),
        "cpu_s": round(cpu_s, 3),
        "wall_s": round(wall_s, 3),
        "cpu_real_time_factor": round(sim_s / cpu_s, 3) if cpu_s > 0 else None,
        "real_time_factor": round(sim_s / wall_s, 3) if wall_s > 0 else None,
        "chunks": sum(r["chunks"] for r in per_episode),
        "components": components,
        "per_episode": per_episode,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sim_bridge.rollout_cli import add_arguments as rollout_arguments

    rollout_arguments(parser)  # the same flags as `mof rollout` (``--workers`` must stay 1)
    parser.add_argument("--warmup", type=int, default=0, help="untimed episodes of the first seed before (default 0)")


def run(args: argparse.Namespace) -> int:
    import torch

    from sim_bridge.rollout_cli import build_loop, eval_seeds, spec_from_args

    try:
        spec = spec_from_args(args)
        seeds = eval_seeds(args.seed, args.episodes)
        if args.workers != 1:
            raise ValueError(f"the breakdown runs in this process: --workers must be 1, got {args.workers}")
        if args.warmup < 0:
            raise ValueError(f"--warmup must be >= 0, got {args.warmup}")
    except ValueError as exc:
        print(f"mof bench rollout: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)  # as every `mof rollout` worker
    try:
        loop = build_loop(spec)
    except (FileNotFoundError, ValueError) as exc:
        print(f"mof bench rollout: {exc}", file=sys.stderr)
        return 2
    report = {"task": spec.task, "policy": spec.checkpoint or spec.policy, "seeds": [seeds[0], seeds[-1]],
              "warmup": args.warmup, "torch_threads": torch.get_num_threads(),
              "load_average": [round(x, 2) for x in os.getloadavg()], **breakdown(loop, seeds, args.warmup),
              "spec": asdict(spec)}  # fmt: skip
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{spec.task} ({report['policy']}): {report['sim_s']} sim s in {report['cpu_s']} CPU s "
          f"({report['cpu_real_time_factor']}x real time on CPU, {report['real_time_factor']}x on the wall), "
          f"{report['successes']}/{report['episodes']} successes, load {report['load_average'][0]}")  # fmt: skip
    for name, c in report["components"].items():
        print(f"  {name:18s} {c['ms_per_sim_s']:8.1f} ms per sim s  {100 * c['share']:5.1f} %")
    return 0
