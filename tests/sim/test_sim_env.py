"""sim_bridge.sim_env: observation keys and frames, and determinism of resets."""

from __future__ import annotations

import numpy as np

from mof_core import robot_model as rm


def test_observation_keys_shapes_and_frames(make_env) -> None:
    env = make_env("serving")
    obs = env.reset(seed=8)
    assert obs["ee_left"].shape == obs["ee_right"].shape == obs["base_pose"].shape == (4, 4)
    assert obs["joint_pos"].shape == (len(rm.ACTUATED_JOINTS),) and obs["gripper"].shape == (2,)
    assert not any(k.startswith("images/") for k in obs)  # low-dimensional env
    # EE in the base frame: T_base_ee = T_odom_base⁻¹ T_odom_ee.
    assert np.allclose(obs["base_pose"] @ obs["ee_left"], env.ee_pose_world("left"), atol=1e-9)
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
