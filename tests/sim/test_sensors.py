"""sim_bridge.sensors: the external hand wrench is zero in free space and carries the held
object's weight once the hands lift it (gravity of the hands themselves excluded); the hand's
contacts name what it touches and bound the wrench's force."""

from __future__ import annotations

import numpy as np

from sim_bridge.closed_loop import ClosedLoop, ClosedLoopConfig
from sim_bridge.scripted import ACTION_DT
from sim_bridge.scripted_policy import ScriptedPolicy


def test_wrench_is_zero_in_free_space_and_weighs_the_lifted_tray(make_env) -> None:
    env = make_env("lift_tray")
    obs = env.reset(seed=4)
    assert np.allclose(obs["wrench_left"], 0.0) and np.allclose(obs["wrench_right"], 0.0)
    # The scripted demonstration, executed by the controller to the end of its plan (tray lifted).
    config = ClosedLoopConfig(action_dt=ACTION_DT, zero_latency=True, stop_on_success=False, stop_when_finished=True)
    result = ClosedLoop("lift_tray", ScriptedPolicy("lift_tray", action_dt=ACTION_DT), config, env=env).run_episode(4)
    assert result.success, result.to_dict()
    env.step(None, 0.5)  # hold the tray still (the last command goes stale: the joints hold)
    assert env.success()
    total = np.zeros(3)
    for side in ("left", "right"):
        f = env.observation(images=False)[f"wrench_{side}"][:3]
        total += env.ee_pose_world(side)[:3, :3] @ f  # EE frame -> world
    tray = env.model.body("tray").id
    mass = env.model.body_subtreemass[tray]
    assert np.allclose(total, [0.0, 0.0, -mass * 9.81], atol=0.15 * mass * 9.81), total


def test_both_hands_in_one_pass_equal_each_hand_alone(make_env) -> None:
    env = make_env("lift_tray")
    env.reset(seed=5)
    config = ClosedLoopConfig(action_dt=ACTION_DT, zero_latency=True, stop_on_success=False, stop_when_finished=True)
    ClosedLoop("lift_tray", ScriptedPolicy("lift_tray", action_dt=ACTION_DT), config, env=env).run_episode(5)
    assert env.data.ncon > 0
    both = env.wrench.compute_both(env.data)
    for k, side in enumerate(("left", "right")):
        force, torque = env.wrench.compute(env.data, side)
        assert np.array_equal(both[6 * k : 6 * k + 3], force) and np.array_equal(both[6 * k + 3 : 6 * k + 6], torque)
    assert np.linalg.norm(both[:3]) > 1.0 and np.linalg.norm(both[6:9]) > 1.0  # the tray is held by both hands


def test_contacts_name_what_the_hand_touches_and_bound_its_force(make_env) -> None:
    env = make_env("lift_tray")
    env.reset(seed=5)
    assert env.wrench.contacts(env.data, "left") == [] and env.wrench.contacts(env.data, "right") == []  # free space
    config = ClosedLoopConfig(action_dt=ACTION_DT, zero_latency=True, stop_on_success=False, stop_when_finished=True)
    ClosedLoop("lift_tray", ScriptedPolicy("lift_tray", action_dt=ACTION_DT), config, env=env).run_episode(5)
    tray = env.model.body("tray").id
    for side in ("left", "right"):
        contacts = env.wrench.contacts(env.data, side)
        assert contacts, side
        hand = {env.model.body(b).name for b in env.wrench.hands[side]}
        # every pair is (a body of this hand, a body outside it), the largest force first
        assert all(h in hand and o not in hand for h, o, _ in contacts)
        forces = [f for _, _, f in contacts]
        assert forces == sorted(forces, reverse=True) and all(f >= 0.0 for f in forces)
        # holding the tray: what the hand touches is the tray's
        others = {env.model.body(o).id for _, o, _ in contacts}
        assert all(int(env.model.body_rootid[o]) == int(env.model.body_rootid[tray]) for o in others), contacts
        # the net force is at most the sum of the contacts' magnitudes (and they do not all cancel)
        force, _ = env.wrench.compute(env.data, side)
        assert 1.0 < np.linalg.norm(force) <= sum(forces) + 1e-9
