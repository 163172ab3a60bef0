"""A recorded demonstration is executable: its actions, replayed as chunks by a policy that has
memorized them (`sim_bridge.closed_loop.ReplayPolicy`), drive the simulated RB-Y1 through the
whole-body controller with the simulator's own parameter files (admittance on, the real guard
limits) to task success, and do it again from the same seed.

This is what a perfect learned policy would do with the episode store's actions, so it checks
the recording convention end to end: actions in the odometry frame (converted with the base
pose at each chunk's stamp), action k the target for t₀ + k·dt: the replay leaves the tray
where the demonstration left it. Counted in sim time; nothing is timed."""

from __future__ import annotations

import numpy as np

from sim_bridge.closed_loop import ClosedLoop, ClosedLoopConfig, ReplayPolicy
from sim_bridge.scripted_policy import ScriptedPolicy

SEED = 1_000_001


def test_recorded_lift_tray_demo_replays_to_success_through_the_controller(make_env) -> None:
    env = make_env("lift_tray")
    recorder = ClosedLoop("lift_tray", ScriptedPolicy("lift_tray"),
                          ClosedLoopConfig(zero_latency=True, record=True, stop_on_success=False,
                                           stop_when_finished=True), env=env)  # fmt: skip
    env.reset(SEED)
    initial_tray = env.object_pose("tray")
    demo = recorder.run_episode(SEED)
    assert demo.success, demo.to_dict()
    actions = demo.arrays()["action"]
    demo_tray = env.object_pose("tray")  # where the demonstration left it (world = odometry)
    env.reset(SEED)
    assert not env.success()  # the scene starts unsolved
    replay = ClosedLoop("lift_tray", ReplayPolicy(actions),
                        ClosedLoopConfig(zero_latency=True, stop_on_success=False, episode_time=demo.duration_s),
                        env=env)  # fmt: skip
    result = replay.run_episode(SEED)
    assert result.success and not result.guard_latched, result.to_dict()
    assert result.chunks_refused == 0 and result.first_over_limit_s is None
    # The same chunks at the same sim times from the same state (the demo's were planned live, the
    # replay's come from the float32 recording): the tray ends where the demonstration left it
    # (measured 6e-7 m). Sending the odometry-frame actions as base-frame ones still lifts the tray
    # here (the base barely moves in lift_tray) but leaves it 3.4 cm off.
    replay_tray = env.object_pose("tray")
    assert float(np.linalg.norm(replay_tray[:3, 3] - demo_tray[:3, 3])) < 1e-3
    lifted = replay_tray[2, 3] - initial_tray[2, 3]
    assert lifted > 0.05, lifted
