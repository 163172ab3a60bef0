"""sim_bridge.scripted_policy: chunks planned from observations only, in the observation's base
frame, on the observation's clock; executed by the whole-body controller they solve lift_tray."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mof_core.action_space import ActionLayout
from sim_bridge.scripted_policy import ScriptedPolicy
from sim_bridge.sim_env import invert_pose
from sim_bridge.tasks.plan import ACTION_DT


def _world_targets(actions: np.ndarray, base: np.ndarray) -> np.ndarray:
    """(H, 2, 4, 4) tool-centre targets in the odometry frame, decoded independently of the
    policy's encoder: x = c¹, y = c², z = c¹ × c²."""
    layout = ActionLayout.bimanual()
    out = np.zeros((actions.shape[0], 2, 4, 4))
    for i, row in enumerate(actions):
        for k, side in enumerate(("left", "right")):
            arm = layout.arm(side)
            t = np.eye(4)
            t[:3, 0], t[:3, 1] = row[arm.rot_col1], row[arm.rot_col2]
            t[:3, 2] = np.cross(t[:3, 0], t[:3, 1])
            t[:3, 3] = row[arm.position]
            out[i, k] = base @ t
    return out


def _moved(obs: dict[str, np.ndarray], motion: np.ndarray) -> dict[str, np.ndarray]:
    """The same world seen from a base moved by ``motion`` (odometry frame): every base-frame
    pose re-expressed in the new base frame, the world poses unchanged."""
    base = obs["base_pose"]
    new_base = motion @ base
    to_new = invert_pose(new_base) @ base
    out = dict(obs)
    out["base_pose"] = new_base
    for key, value in obs.items():
        if key in ("ee_left", "ee_right") or key.startswith("objects/"):
            out[key] = to_new @ value
    return out


def test_chunk_is_in_the_base_frame_of_the_observation(make_env) -> None:  # type: ignore[no-untyped-def]
    """lift_tray (fixed base): the same world seen from a moved base gives other actions and
    the same world targets."""
    env = make_env("lift_tray")
    obs = env.reset(seed=4)
    a = ScriptedPolicy("lift_tray", horizon=16).plan(obs)
    assert a.shape == (16, 20)
    world = _world_targets(a, obs["base_pose"])
    # Action 0 is the target for now: where the hands are (measured by MuJoCo's sites).
    assert np.allclose(world[0, 0], env.ee_pose_world("left"), atol=1e-9)
    assert np.allclose(world[0, 1], env.ee_pose_world("right"), atol=1e-9)
    # The plan moves (a script that holds still would satisfy everything else).
    assert np.linalg.norm(world[-1, :, :3, 3] - world[0, :, :3, 3]) > 0.02
    rng = np.random.default_rng(0)
    for _ in range(3):
        motion = np.eye(4)
        motion[:3, :3] = Rotation.from_euler("z", rng.uniform(-0.5, 0.5)).as_matrix()
        motion[:2, 3] = rng.uniform(-0.3, 0.3, 2)
        seen = _moved(obs, motion)
        b = ScriptedPolicy("lift_tray", horizon=16).plan(seen)
        assert not np.allclose(a, b, atol=1e-3)  # expressed in another frame ...
        assert np.allclose(_world_targets(b, seen["base_pose"]), world, atol=1e-9)  # ... the same targets


@pytest.mark.parametrize("task", ["serving", "pouring"])
def test_mobile_chunk_depends_on_the_scene_in_the_base_frame(task, make_env) -> None:  # type: ignore[no-untyped-def]
    """Mobile tasks drive along the base's heading by the table's distance in the base frame:
    the whole scene moved with the base gives the same base-frame chunk; the base moved
    alone (the table nearer) a shorter drive."""
    env = make_env(task)
    obs = env.reset(seed=4)
    h = 200  # past the end of the plan: the rest is previewed from the observation at hand
    a = ScriptedPolicy(task, horizon=h).plan(obs)
    shift = np.eye(4)
    shift[:2, 3] = [0.7, -0.4]
    rigid = dict(obs, base_pose=shift @ obs["base_pose"])
    assert np.allclose(ScriptedPolicy(task, horizon=h).plan(rigid), a, atol=1e-9)
    # The base 0.1 m nearer the table, the hands and the world unchanged: the plan drives
    # 0.1 m less; what it does at the table is placed by the table and the objects, so those
    # targets end at the same place in the world (pouring: both hands; serving: the right
    # hand, while the left, holding the plate fixed in the base frame, ends 0.1 m short).
    nearer = np.eye(4)
    nearer[0, 3] = 0.1
    seen = _moved(obs, nearer)
    b = ScriptedPolicy(task, horizon=h).plan(seen)
    wa, wb = _world_targets(a, obs["base_pose"]), _world_targets(b, seen["base_pose"])
    assert np.allclose(wa[0], wb[0], atol=1e-9)  # both start where the hands are
    # (To 2 mm: the drive runs along the base's heading, level to a few mrad, and pouring's pour
    # pose is base-relative.)
    assert np.allclose(wa[-1, 1], wb[-1, 1], atol=2e-3)
    if task == "serving":
        assert np.allclose(wa[-1, 0, :3, 3] - wb[-1, 0, :3, 3], [0.1, 0.0, 0.0], atol=2e-3)
        assert a[-1, 0] - a[0, 0] > 0.2  # it did drive
    else:
        assert np.allclose(wa[-1, 0], wb[-1, 0], atol=2e-3)


def test_action_i_is_the_target_for_t_plus_i_dt(make_env) -> None:  # type: ignore[no-untyped-def]
    env = make_env("lift_tray")
    obs = env.reset(seed=2)
    policy = ScriptedPolicy("lift_tray", horizon=16)
    first = policy.plan(obs)
    # The same scene seen 3 steps later: the chunk is the first one moved on by 3 actions.
    later = dict(obs, time=np.array(float(obs["time"]) + 3 * ACTION_DT))
    shifted = policy.plan(later)
    assert np.allclose(shifted[:-3], first[3:], atol=1e-9)
    # Half a step later: each action halfway between two planned ones (positions).
    half = dict(obs, time=np.array(float(obs["time"]) + 0.5 * ACTION_DT))
    mid = policy.plan(half)
    assert np.allclose(mid[:-1, 0:3], 0.5 * (first[:-1, 0:3] + first[1:, 0:3]), atol=1e-9)
    # A clock that runs backwards is refused.
    with pytest.raises(ValueError, match="before"):
        policy.plan(dict(obs, time=np.array(float(obs["time"]) - 1.0)))


def test_phases_are_resolved_from_the_observed_objects(make_env) -> None:  # type: ignore[no-untyped-def]
    """The reach targets follow the tray in the observation, not the simulator's tray."""
    env = make_env("lift_tray")
    obs = env.reset(seed=5)
    h = 16
    base = ScriptedPolicy("lift_tray", horizon=h).plan(obs)
    shift = np.eye(4)
    shift[1, 3] = 0.05  # the tray 5 cm further left in the base frame
    seen = dict(obs, **{"objects/tray": shift @ obs["objects/tray"]})
    moved = ScriptedPolicy("lift_tray", horizon=h).plan(seen)
    # Pre-grasp reached at step 13 (2.6 s): both hands 5 cm further left.
    layout = ActionLayout.bimanual()
    for side in ("left", "right"):
        p = layout.arm(side).position
        assert np.allclose(moved[13, p] - base[13, p], [0.0, 0.05, 0.0], atol=1e-6)


def test_bad_observations_are_refused() -> None:
    policy = ScriptedPolicy("lift_tray")
    with pytest.raises(ValueError, match="time"):
        policy.plan({"base_pose": np.eye(4), "ee_left": np.eye(4), "ee_right": np.eye(4)})
    with pytest.raises(ValueError, match="ee_right"):
        policy.plan({"time": np.array(0.0), "base_pose": np.eye(4), "ee_left": np.eye(4)})
    with pytest.raises(ValueError, match="horizon"):
        ScriptedPolicy("lift_tray", horizon=0)
    with pytest.raises(ValueError, match="action_dt"):
        ScriptedPolicy("lift_tray", action_dt=0.1)


def test_scripted_chunks_through_the_controller_lift_the_tray() -> None:
    """ScriptedPolicy fed the live observation every 1.6 s, its chunks executed by the
    WholeBodyController (100 Hz, the sim's controller configuration) in lockstep with SimEnv."""
    from sim_bridge.closed_loop import ClosedLoop, ClosedLoopConfig

    loop = ClosedLoop("lift_tray", ScriptedPolicy("lift_tray"), ClosedLoopConfig(zero_latency=True))
    for seed in (1_000_000, 1_000_001):
        result = loop.run_episode(seed)
        assert result.success and not result.guard_latched, result.to_dict()
        assert result.peak_wrist_force_n < 60.0, result.to_dict()
