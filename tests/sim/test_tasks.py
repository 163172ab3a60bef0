"""Each task: its success check holds after the scripted demonstration (executed by the
controller, as `mof demos` does) and not after a do-nothing rollout; randomization is seeded
and varies; evaluation seeds are held out; its objects are bodies with meaningful poses; its
phases read only a WorldView."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.actuation import JointCommand
from sim_bridge.closed_loop import ClosedLoop, ClosedLoopConfig
from sim_bridge.scripted import ACTION_DT
from sim_bridge.scripted_policy import ScriptedPolicy
from sim_bridge.tasks import EVAL_SEEDS, TASKS, TRAIN_SEEDS, is_eval_seed
from sim_bridge.tasks.plan import ObservationView

SEEDS = {"lift_tray": (3, 11), "serving": (5,), "pouring": (7,)}


@pytest.mark.parametrize("task", sorted(TASKS))
def test_scripted_demo_succeeds_and_doing_nothing_fails(task, make_env) -> None:  # type: ignore[no-untyped-def]
    env = make_env(task)
    config = ClosedLoopConfig(action_dt=ACTION_DT, zero_latency=True, stop_on_success=False, stop_when_finished=True)
    demo = ClosedLoop(task, ScriptedPolicy(task, action_dt=ACTION_DT), config, env=env)
    for seed in SEEDS.get(task, (1,)):
        result = demo.run_episode(seed)
        assert result.success, f"{task} seed {seed}: scripted demo failed: {result.to_dict()}"
        assert env.success()  # still so at the end of the plan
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


@pytest.mark.parametrize("task", sorted(TASKS))
def test_objects_are_bodies_and_tables_are_their_top_surface(task, make_env) -> None:  # type: ignore[no-untyped-def]
    env = make_env(task)
    env.reset(6)
    m, d = env.model, env.data
    poses = env.task.object_poses(m, d)
    assert tuple(poses) == env.task.objects and len(env.task.objects) >= 1
    for name, world in poses.items():
        assert np.allclose(world[:3, 3], d.xpos[m.body(name).id])
    if "table" in poses:
        # The table's pose is the centre of its top surface: the top geom's upper face.
        top = m.geom("table_top").id
        surface = d.geom_xpos[top] + d.geom_xmat[top].reshape(3, 3) @ np.array([0.0, 0.0, m.geom_size[top][2]])
        assert np.allclose(poses["table"][:3, 3], surface, atol=1e-9)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_phases_read_the_same_from_an_observation(task, make_env) -> None:  # type: ignore[no-untyped-def]
    """Each phase of the plan resolves to the same waypoints from the SimEnv and from the
    observation dict of the same instant."""
    env = make_env(task)
    obs = env.reset(9)
    view = ObservationView(obs)
    for live, seen in zip(env.task.phases(), env.task.phases(), strict=True):
        a, b = live(env), seen(view)
        assert len(a) == len(b) >= 1
        for wa, wb in zip(a, b, strict=True):
            assert wa.duration == wb.duration and wa.gripper == wb.gripper
            assert wa.base_forward == pytest.approx(wb.base_forward, abs=1e-9)
            for side in ("left", "right"):
                ta, tb = getattr(wa, side), getattr(wb, side)
                assert (ta is None) == (tb is None)
                if ta is not None:
                    assert np.allclose(ta, tb, atol=1e-9)
