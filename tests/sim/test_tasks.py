"""Each task: its success check holds after the scripted demonstration and not after a
do-nothing rollout; randomization is seeded and varies; evaluation seeds are held out."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.actuation import JointCommand
from sim_bridge.scripted import ScriptedDemo
from sim_bridge.tasks import EVAL_SEEDS, TASKS, TRAIN_SEEDS, is_eval_seed

SEEDS = {"lift_tray": (3, 11), "serving": (5,), "pouring": (7,)}


@pytest.mark.parametrize("task", sorted(TASKS))
def test_scripted_demo_succeeds_and_doing_nothing_fails(task, make_env) -> None:  # type: ignore[no-untyped-def]
    env = make_env(task)
    demo = ScriptedDemo(env)
    for seed in SEEDS.get(task, (1,)):
        record = demo.run(seed, record=False)
        assert record.success, f"{task} seed {seed}: scripted demo failed"
        assert env.success()
    env.reset(SEEDS.get(task, (1,))[0])
    hold = JointCommand.hold(env.task.initial_gripper)
    for _ in range(int(env.task.time_limit / 0.1)):
        env.step(hold, 0.1)
    assert not env.success(), f"{task}: success without doing anything"


@pytest.mark.parametrize("task", sorted(TASKS))
def test_randomization_is_seeded(task, make_env) -> None:  # type: ignore[no-untyped-def]
    env = make_env(task)
    env.reset(21)
    a = env.data.qpos.copy()
    env.reset(21)
    assert np.array_equal(a, env.data.qpos)
    env.reset(22)
    assert not np.allclose(a, env.data.qpos, atol=1e-4)


def test_evaluation_seeds_are_held_out() -> None:
    assert set(EVAL_SEEDS).isdisjoint(TRAIN_SEEDS)
    assert is_eval_seed(EVAL_SEEDS.start) and not is_eval_seed(0)


def test_reset_refuses_negative_seed(make_env) -> None:
    with pytest.raises(ValueError, match="seed"):
        make_env("lift_tray").reset(-1)
