"""`mof bench rollout`: exclusive per-component CPU accounting of `mof rollout`'s loop that adds up
to the episodes' CPU time and leaves the loop (and its results) as it was."""

from __future__ import annotations

import json

from mof_core.cli import main
from mof_core.control.controller import WholeBodyController
from sim_bridge.rollout_bench import COMPONENTS, ExclusiveTimers, breakdown
from sim_bridge.rollout_cli import RolloutSpec, build_loop
from sim_bridge.tasks import EVAL_SEEDS

#: the per-episode fields that depend on the machine, not on the episode
_MACHINE = ("wall_s", "cpu_s", "real_time_factor", "mean_latency_s")


def test_exclusive_timers_charge_nested_calls_once() -> None:
    ticks = iter([0.0, 1.0, 3.0, 6.0, 10.0, 11.0])  # outer start, inner start/end, outer end, inner again
    timers = ExclusiveTimers(clock=lambda: next(ticks))
    inner = timers.wrap(lambda: None, "inner")
    outer = timers.wrap(lambda: inner(), "outer")
    outer()  # outer 0 → 6 containing inner 1 → 3
    inner()  # 10 → 11, at the top level
    assert timers.seconds == {"outer": 4.0, "inner": 3.0}


def test_breakdown_adds_up_and_leaves_the_loop_unchanged(capsys) -> None:  # type: ignore[no-untyped-def]
    spec = RolloutSpec(task="lift_tray", policy="scripted", episode_time=1.0, zero_latency=True)
    loop = build_loop(spec)
    seeds = [EVAL_SEEDS.start, EVAL_SEEDS.start + 1]
    plain = [loop.run_episode(s).to_dict() for s in seeds]
    report = breakdown(loop, seeds)
    for a, b in zip(plain, report["per_episode"]):
        assert {k: v for k, v in a.items() if k not in _MACHINE} == {k: v for k, v in b.items() if k not in _MACHINE}
    components = report["components"]
    assert set(components) <= set(COMPONENTS)
    assert {"physics", "controller", "controller_inputs", "wrench_sensors", "policy_plan", "reset", "loop"} <= set(components)
    total = sum(c["cpu_s"] for c in components.values())
    assert abs(total - report["cpu_s"]) <= 0.002 * len(components)  # each figure rounded to 1 ms
    assert abs(sum(c["share"] for c in components.values()) - 1.0) <= 1e-3 * len(components)
    assert report["sim_s"] == round(sum(r["duration_s"] for r in plain), 3)
    # every timer is gone again: the instance attributes removed, the controller class restored
    assert "step" not in vars(loop.env) and "_feed" not in vars(loop) and "plan" not in vars(loop.policy)
    assert WholeBodyController.step.__name__ == "step"

    assert main(["bench", "rollout", "--policy", "scripted", "--task", "lift_tray", "--episodes", "1",
                 "--episode-time", "1.0", "--zero-latency", "--json"]) == 0  # fmt: skip
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["episodes"] == 1 and out["torch_threads"] == 1 and out["spec"]["policy"] == "scripted"
    assert out["cpu_real_time_factor"] == round(out["sim_s"] / out["cpu_s"], 3)
    assert main(["bench", "rollout", "--policy", "scripted", "--task", "lift_tray", "--episodes", "1", "--workers", "2"]) == 2
    assert "--workers must be 1" in capsys.readouterr().err
