"""sim_bridge.sim_env: observation keys and frames (checked against MuJoCo's own site and body
poses), object poses, and determinism of resets."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mof_core import robot_model as rm


def _mujoco_pose(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """4x4 from a MuJoCo position and (w, x, y, z) quaternion, via mju_quat2Mat."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = mat.reshape(3, 3), pos
    return out


def _site_pose(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> np.ndarray:
    """A site's world pose: its body's xpos/xquat composed with the site's fixed offset."""
    sid = model.site(name).id
    body = _mujoco_pose(data.xpos[model.site_bodyid[sid]], data.xquat[model.site_bodyid[sid]])
    return body @ _mujoco_pose(model.site_pos[sid], model.site_quat[sid])


def test_observation_keys_shapes_and_frames(make_env) -> None:
    env = make_env("serving")
    obs = env.reset(seed=8)
    assert obs["ee_left"].shape == obs["ee_right"].shape == obs["base_pose"].shape == (4, 4)
    assert obs["joint_pos"].shape == (len(rm.ACTUATED_JOINTS),) and obs["gripper"].shape == (2,)
    assert not any(k.startswith("images/") for k in obs)  # low-dimensional env
    # EE in the base frame: T_base_ee = T_odom_base⁻¹ T_odom_ee, from MuJoCo's quaternions.
    m, d = env.model, env.data
    base = _mujoco_pose(d.xpos[m.body("base").id], d.xquat[m.body("base").id])
    assert np.allclose(obs["base_pose"], base, atol=1e-9)
    for side in ("left", "right"):
        ee = np.linalg.solve(base, _site_pose(m, d, rm.EE_FRAMES[side].name))
        assert np.allclose(obs[f"ee_{side}"], ee, atol=1e-9)
    # Objects: the task's bodies, in the same base frame.
    assert {k for k in obs if k.startswith("objects/")} == {f"objects/{n}" for n in env.task.objects}
    for name in env.task.objects:
        world = _mujoco_pose(d.xpos[m.body(name).id], d.xquat[m.body(name).id])
        assert np.allclose(env.object_pose(name), world, atol=1e-9)
        assert np.allclose(obs[f"objects/{name}"], np.linalg.solve(base, world), atol=1e-9)
    # At reset the robot stands at home and the odometry origin.
    assert np.allclose(obs["joint_pos"], [rm.HOME_POSITIONS[j] for j in rm.ACTUATED_JOINTS], atol=0.02)
    assert np.linalg.norm(obs["base_pose"][:2, 3]) < 0.01
    names, q, qd = env.joint_state()
    assert set(rm.ACTUATED_JOINTS + rm.WHEEL_JOINTS + rm.GRIPPER_JOINTS) == set(names)
    assert len(q) == len(qd) == len(names)


def test_same_seed_same_rollout(make_env) -> None:
    from sim_bridge.actuation import JointCommand

    env = make_env("lift_tray")
    runs = []
    for _ in range(2):
        env.reset(seed=5)
        v = np.zeros(24)
        v[rm.COMMAND_JOINTS.index("left_arm_1")] = 0.2
        for _ in range(5):
            env.step(JointCommand(v, np.zeros(2)), 0.1)
        runs.append(env.data.qpos.copy())
    assert np.array_equal(runs[0], runs[1])


def test_objects_in_the_base_frame_follow_the_base(make_env) -> None:  # type: ignore[no-untyped-def]
    """Driving forward 0.2 m brings the (fixed) table 0.2 m nearer in the base frame."""
    from mof_core.control.base_drive import DifferentialDrive
    from sim_bridge.actuation import JointCommand

    env = make_env("serving")
    before = env.reset(seed=3)
    v = np.zeros(24)
    v[[rm.COMMAND_JOINTS.index(j) for j in rm.WHEEL_JOINTS]] = DifferentialDrive.rby1().wheel_velocities(0.2, 0.0)
    for _ in range(10):
        env.step(JointCommand(v, np.array(env.task.initial_gripper)), 0.1)
    env.step(JointCommand.hold(env.task.initial_gripper), 0.5)
    after = env.observation()
    travelled = np.linalg.solve(before["base_pose"], after["base_pose"])[0, 3]
    assert travelled > 0.1
    nearer = before["objects/table"][0, 3] - after["objects/table"][0, 3]
    assert nearer == pytest.approx(travelled, abs=0.005)
    # The world pose of the table did not move.
    assert np.allclose(after["base_pose"] @ after["objects/table"], before["base_pose"] @ before["objects/table"], atol=1e-6)
    with pytest.raises(ValueError, match="no object"):
        env.object_pose("tray")
