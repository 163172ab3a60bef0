"""mof_core.proprio: EE poses in the base frame agree with MuJoCo's kinematics; gripper closure."""

from __future__ import annotations

import numpy as np
import pytest

from mof_core import robot_model as rm
from mof_core.proprio import REQUIRED_JOINTS, ProprioceptionModel, gripper_closure


@pytest.fixture(scope="module")
def proprio() -> ProprioceptionModel:
    return ProprioceptionModel()


def _mujoco_ee_in_base(qpos_joints: dict[str, float], base_xyz, base_quat_wxyz) -> dict[str, np.ndarray]:
    """Independent reference: MuJoCo forward kinematics with the base anywhere in the world."""
    import mujoco

    model = mujoco.MjModel.from_xml_path(str(rm.resolve_model_path()))
    data = mujoco.MjData(model)
    free = model.joint(rm.MJCF_FREE_JOINT).qposadr[0]
    data.qpos[free : free + 3] = base_xyz
    data.qpos[free + 3 : free + 7] = base_quat_wxyz
    for name, value in qpos_joints.items():
        data.qpos[model.joint(name).qposadr[0]] = value
    mujoco.mj_kinematics(model, data)

    def pose(body: str) -> np.ndarray:
        t = np.eye(4)
        t[:3, :3] = data.xmat[model.body(body).id].reshape(3, 3)
        t[:3, 3] = data.xpos[model.body(body).id]
        return t

    world_base = pose("base")
    return {side: np.linalg.inv(world_base) @ pose(spec.parent_body) @ spec.offset for side, spec in rm.EE_FRAMES.items()}


def test_ee_poses_match_mujoco_for_random_configurations(proprio: ProprioceptionModel) -> None:
    rng = np.random.default_rng(0)
    names = list(REQUIRED_JOINTS)
    for _ in range(5):
        q = {n: float(rng.uniform(-0.8, 0.8)) for n in rm.ACTUATED_JOINTS}
        q.update({n: 0.0 for n in rm.GRIPPER_JOINTS})
        quat = rng.normal(size=4)
        ref = _mujoco_ee_in_base(q, rng.normal(size=3), quat / np.linalg.norm(quat))
        left, right = proprio.ee_poses(names, np.array([q[n] for n in names]))
        np.testing.assert_allclose(left, ref["left"], atol=1e-6)
        np.testing.assert_allclose(right, ref["right"], atol=1e-6)


def test_observation_shapes_order_and_base_pose(proprio: ProprioceptionModel) -> None:
    names = ["right_wheel", *reversed(REQUIRED_JOINTS)]  # any order, extra joints ignored
    values = {n: 0.01 * i for i, n in enumerate(names)}
    jp = np.array([[values[n] for n in names]] * 2)
    base = np.stack([np.eye(4)] * 2)
    base[1, 0, 3] = 1.5
    obs = proprio.observation(names, jp, base)
    assert obs["ee_left"].shape == (2, 4, 4) and obs["gripper"].shape == (2, 2)
    np.testing.assert_allclose(obs["joint_pos"][0], [values[n] for n in rm.ACTUATED_JOINTS], atol=1e-7)
    np.testing.assert_allclose(obs["base_pose"][1, 0, 3], 1.5)
    # the EE poses are in the base frame: they do not move when only the base moves
    np.testing.assert_allclose(obs["ee_left"][0], obs["ee_left"][1])


def test_missing_joints_are_named(proprio: ProprioceptionModel) -> None:
    names = [n for n in REQUIRED_JOINTS if n != "left_arm_3"]
    with pytest.raises(ValueError, match="left_arm_3"):
        proprio.observation(names, np.zeros((1, len(names))), np.eye(4)[None])


def test_gripper_closure_maps_travel_to_zero_one() -> None:
    np.testing.assert_allclose(gripper_closure(np.array(0.0)), 1.0)
    np.testing.assert_allclose(gripper_closure(np.array([-rm.FINGER_TRAVEL, rm.FINGER_TRAVEL])), [0.0, 0.0])
    np.testing.assert_allclose(gripper_closure(np.array(-0.5 * rm.FINGER_TRAVEL)), 0.5)
    np.testing.assert_allclose(gripper_closure(np.array(2.0)), 0.0)  # clipped


def test_observation_from_joint_states_matches_the_simulator(proprio: ProprioceptionModel) -> None:
    """What the policy node computes from /joint_states + /odom equals what `mof demos` recorded."""
    import mujoco

    from sim_bridge.actuation import N_VELOCITY, JointCommand
    from sim_bridge.model import SimModelConfig
    from sim_bridge.sim_env import SimEnv

    env = SimEnv("lift_tray", SimModelConfig(cameras=()))
    try:
        env.reset(seed=3)
        rng = np.random.default_rng(3)
        for gripper in ((0.0, 0.0), (0.6, 0.3), (1.0, 1.0)):
            velocity = np.zeros(N_VELOCITY)
            velocity[: len(rm.ACTUATED_JOINTS)] = rng.uniform(-0.2, 0.2, len(rm.ACTUATED_JOINTS))
            env.step(JointCommand(velocity, np.array(gripper)), duration=0.4)
            # mj_step leaves xpos/site poses at the state before its integration (one physics
            # step behind qpos); recompute them for the state /joint_states reports.
            mujoco.mj_forward(env.model, env.data)
            names, positions, _ = env.joint_state()
            ref = env.observation(images=False)
            obs = proprio.observation(names, positions[None], env.base_pose()[None])
            for key in ("ee_left", "ee_right", "joint_pos", "base_pose"):
                np.testing.assert_allclose(obs[key][0], ref[key], atol=1e-5, err_msg=key)
            np.testing.assert_allclose(obs["gripper"][0], ref["gripper"], atol=1e-4)
    finally:
        env.close()
