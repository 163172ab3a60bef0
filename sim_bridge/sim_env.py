"""SimEnv: the simulated RB-Y1 with one task, without ROS.

    env = SimEnv("lift_tray", SimModelConfig(cameras=()))   # low-dimensional (no rendering)
    obs = env.reset(seed=3)
    env.step(JointCommand(velocity, gripper), duration=0.01)
    env.observation(); env.success()

Frames: the odometry frame is MuJoCo's world frame (exact odometry); ``base_pose`` is the pose
of the ``base`` body in it, and ``ee_left`` / ``ee_right`` are the tool-centre sites in the base
frame: T_base_ee = T_odom_base⁻¹ · T_odom_ee.

Observation keys (those of the episode store): ``ee_left``, ``ee_right`` (4, 4), ``gripper`` (2,)
measured closure (left, right) in [0, 1], ``base_pose`` (4, 4), ``joint_pos`` (22,) in
ACTUATED_JOINTS order, ``images/<camera>`` (H, W, 3) uint8 when rendering; plus ``time``, the
two wrenches ``wrench_left`` / ``wrench_right`` (6,) [f; τ] in the EE frames, and ``base_twist``
(6,) [v; ω] in the base frame; and ``objects/<name>`` (4, 4) for each of the task's objects
(`Task.objects`), in the base frame of that step: T_base_obj = T_odom_base⁻¹ · T_odom_obj.

SimEnv is a `sim_bridge.tasks.plan.WorldView` (base, tool centres and objects in the odometry
frame), which is what a task's scripted phases read.
"""

from __future__ import annotations

import mujoco
import numpy as np

from mof_core import robot_model as rm
from sim_bridge.actuation import ActuationGains, JointCommand, JointVelocityActuation
from sim_bridge.model import SimModelConfig, compile_spec, load_robot_spec
from sim_bridge.sensors import HandWrench
from sim_bridge.tasks import make_task
from sim_bridge.tasks.base import Task, body_pose, invert_pose, set_finger_opening, site_pose_world

__all__ = ["SimEnv", "invert_pose", "make_task"]


class SimEnv:
    """One MuJoCo world: the robot, a task's objects, actuation, sensors and cameras."""

    def __init__(
        self,
        task: str | Task,
        config: SimModelConfig | None = None,
        gains: ActuationGains | None = None,
        settle_time: float = 0.5,
    ) -> None:
        self.config = config or SimModelConfig()
        self.task = make_task(task)
        spec = load_robot_spec(self.config)
        self.task.build(spec)
        self.model = compile_spec(spec)
        self.data = mujoco.MjData(self.model)
        self.task.bind(self.model)
        self.actuation = JointVelocityActuation(self.model, gains)
        self.wrench = HandWrench(self.model)
        self.settle_time = float(settle_time)
        self.seed: int | None = None
        self._renderer = None
        if self.config.cameras:
            from sim_bridge.render import CameraRenderer

            self._renderer = CameraRenderer(self.model, self.config.cameras, self.config.image_size)
        self._base_id = self.model.body("base").id
        self._joint_qpos = np.array([self.model.joint(j).qposadr[0] for j in rm.ACTUATED_JOINTS])
        self._all_joints = rm.ACTUATED_JOINTS + rm.WHEEL_JOINTS + rm.GRIPPER_JOINTS
        self._all_qpos = np.array([self.model.joint(j).qposadr[0] for j in self._all_joints])
        self._all_dof = np.array([self.model.joint(j).dofadr[0] for j in self._all_joints])
        self._home = np.array([rm.HOME_POSITIONS[j] for j in rm.ACTUATED_JOINTS])

    # ----------------------------------------------------------------------------- episode
    def reset(self, seed: int) -> dict[str, np.ndarray]:
        """Start an episode: robot at home, objects randomized from ``seed``, scene settled."""
        seed = int(seed)
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._joint_qpos] = self._home
        self._open_fingers()
        mujoco.mj_kinematics(self.model, self.data)
        self.task.randomize(self.model, self.data, rng)
        mujoco.mj_forward(self.model, self.data)
        self.actuation.reset(self.data, gripper=self.task.initial_gripper)
        # Let contacts, grasps and the base suspension settle under a hold command.
        n = round(self.settle_time / self.model.opt.timestep)
        for _ in range(n):
            self._physics_step()
        self.task.after_settle(self.model, self.data)
        self.seed = seed
        return self.observation()

    def _open_fingers(self) -> None:
        for side in ("left", "right"):
            set_finger_opening(self.model, self.data, side, rm.FINGER_TRAVEL)

    def _physics_step(self) -> None:
        self.actuation.apply(self.data, self.model.opt.timestep)
        mujoco.mj_step(self.model, self.data)

    def set_command(self, command: JointCommand) -> None:
        """Use ``command`` from the next physics step on (it goes stale after the timeout)."""
        self.actuation.set_command(command)

    def step(self, command: JointCommand | None = None, duration: float | None = None) -> None:
        """Apply ``command`` (None keeps the last one) for ``duration`` seconds of physics
        (one physics step when None)."""
        if command is not None:
            self.actuation.set_command(command)
        h = self.model.opt.timestep
        n = 1 if duration is None else max(1, round(duration / h))
        for _ in range(n):
            self._physics_step()

    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def success(self) -> bool:
        return bool(self.task.success(self.model, self.data))

    # ------------------------------------------------------------------------- observations
    def base_pose(self) -> np.ndarray:
        t = np.eye(4)
        t[:3, :3] = self.data.xmat[self._base_id].reshape(3, 3)
        t[:3, 3] = self.data.xpos[self._base_id]
        return t

    def ee_pose_world(self, side: str) -> np.ndarray:
        return site_pose_world(self.model, self.data, rm.EE_FRAMES[side].name)

    def ee_pose_base(self, side: str) -> np.ndarray:
        return invert_pose(self.base_pose()) @ self.ee_pose_world(side)

    def object_pose(self, name: str) -> np.ndarray:
        """World (odometry) 4x4 pose of one of the task's objects."""
        if name not in self.task.objects:
            raise ValueError(f"{self.task.name} has no object {name!r}; its objects: {list(self.task.objects)}")
        return body_pose(self.model, self.data, name)

    def object_poses_base(self) -> dict[str, np.ndarray]:
        """Every object's pose in the current base frame."""
        base_inv = invert_pose(self.base_pose())
        return {name: base_inv @ world for name, world in self.task.object_poses(self.model, self.data).items()}

    def base_twist(self) -> np.ndarray:
        """[v; ω] of the base in the base frame (MuJoCo's free-joint velocity is world-linear)."""
        rot = self.data.xmat[self._base_id].reshape(3, 3)
        qvel = self.data.qvel
        return np.concatenate([rot.T @ qvel[0:3], qvel[3:6]])

    def joint_state(self) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
        """Every robot joint but the base: names, positions, velocities (for /joint_states)."""
        return self._all_joints, self.data.qpos[self._all_qpos].copy(), self.data.qvel[self._all_dof].copy()

    def render(self) -> dict[str, np.ndarray]:
        if self._renderer is None:
            return {}
        return self._renderer.render(self.data)

    def observation(self, images: bool = True) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {
            "ee_left": self.ee_pose_base("left"),
            "ee_right": self.ee_pose_base("right"),
            "gripper": self.actuation.gripper_state(self.data),
            "base_pose": self.base_pose(),
            "joint_pos": self.data.qpos[self._joint_qpos].copy(),
            "time": np.array(self.time),
            "base_twist": self.base_twist(),
        }
        for side in ("left", "right"):
            f, t = self.wrench.compute(self.data, side)
            obs[f"wrench_{side}"] = np.concatenate([f, t])
        for name, in_base in self.object_poses_base().items():
            obs[f"objects/{name}"] = in_base
        if images:
            for name, image in self.render().items():
                obs[f"images/{name}"] = image
        return obs

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
