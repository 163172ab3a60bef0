"""Joint-velocity actuation of the simulated RB-Y1: what /wbc/joint_command drives.

Command (the /wbc/joint_command contract, docs/interfaces.md): velocities v for
``ACTUATED_JOINTS + WHEEL_JOINTS`` (rad/s) and gripper commands g ∈ [0, 1] (0 open, 1 closed)
for ``left_gripper``, ``right_gripper``.

Per physics step of length h:

* torso, arms, head (position actuators, kp 4000, kv 400): the reference integrates the clipped
  velocity, q_ref ← clip(q_ref + h·clip(v, ±v_max), ctrlrange), and is kept within
  ``max_lead`` of the measured q (anti wind-up when a joint is blocked); ctrl = q_ref. Fed
  forward, as the robot's joint controllers do: the joints' gravity and Coriolis torques
  (qfrc_bias) and (kv + damping)·v, so the joint follows v without sag or lag:
  τ = kp·(q_ref - q) + (kv + d)·(v - q̇) + bias (the feed-forward is dropped while q_ref is
  held at a limit).
* wheels (velocity actuators): ctrl ramps towards clip(v, ±v_max) at ≤ ``wheel_acceleration``
  — the differential-drive base.
* grippers (finger motors): a saturated PD on the driven finger towards a target that moves at
  ``gripper_speed`` to the opening (1 - g)·FINGER_TRAVEL: f = clip(kp·(q* - q) - kd·q̇, ±f_max).

A command that is not finite, has the wrong names or number of entries, or a gripper value
outside [0, 1] is refused with a ValueError naming the problem; the bridge then keeps the last
valid command, and zeroes the velocities once no valid command arrived for ``command_timeout``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from mof_core import robot_model as rm
from mof_core.rigid import all_finite

N_VELOCITY = len(rm.ACTUATED_JOINTS) + len(rm.WHEEL_JOINTS)


@dataclass(frozen=True)
class JointCommand:
    """A validated command: velocities (24,) in COMMAND order, grippers (2,) left, right."""

    velocity: np.ndarray
    gripper: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.velocity, dtype=float)
        g = np.asarray(self.gripper, dtype=float)
        if v.shape != (N_VELOCITY,):
            raise ValueError(f"JointCommand.velocity must have {N_VELOCITY} entries, got shape {v.shape}")
        if g.shape != (2,):
            raise ValueError(f"JointCommand.gripper must have 2 entries (left, right), got shape {g.shape}")
        if not all_finite(v):
            bad = [rm.COMMAND_JOINTS[i] for i in np.flatnonzero(~np.isfinite(v))]
            raise ValueError(f"JointCommand.velocity not finite for {bad}")
        if not all_finite(g) or g.min() < 0.0 or g.max() > 1.0:
            raise ValueError(f"JointCommand.gripper must be finite and in [0, 1], got {g.tolist()}")
        object.__setattr__(self, "velocity", v)
        object.__setattr__(self, "gripper", g)

    @classmethod
    def hold(cls, gripper: Sequence[float] = (0.0, 0.0)) -> JointCommand:
        return cls(np.zeros(N_VELOCITY), np.asarray(gripper, dtype=float))

    @classmethod
    def from_message(
        cls, names: Sequence[str], velocity: Sequence[float], position: Sequence[float]
    ) -> JointCommand:
        """Parse a /wbc/joint_command (sensor_msgs/JointState fields); ValueError on bad input.

        ``names`` must be exactly COMMAND_JOINTS (any order); velocities of the gripper entries
        are ignored, their positions are the gripper commands.
        """
        names = list(names)
        if len(names) != len(rm.COMMAND_JOINTS):
            raise ValueError(f"joint command has {len(names)} names, expected {len(rm.COMMAND_JOINTS)} ({list(rm.COMMAND_JOINTS)})")
        if len(set(names)) != len(names):
            raise ValueError("joint command has duplicate names")
        missing = sorted(set(rm.COMMAND_JOINTS) - set(names))
        if missing:
            unknown = sorted(set(names) - set(rm.COMMAND_JOINTS))
            raise ValueError(f"joint command lacks {missing} (unknown: {unknown})")
        if len(velocity) != len(names):
            raise ValueError(f"joint command has {len(velocity)} velocities for {len(names)} names")
        if len(position) != len(names):
            raise ValueError(f"joint command has {len(position)} positions for {len(names)} names (gripper commands are positions)")
        index = {n: i for i, n in enumerate(names)}
        v = np.array([velocity[index[n]] for n in rm.COMMAND_JOINTS[:N_VELOCITY]], dtype=float)
        g = np.array([position[index[n]] for n in rm.GRIPPER_COMMANDS], dtype=float)
        return cls(v, g)


@dataclass(frozen=True)
class ActuationGains:
    max_lead: float = 0.15
    gripper_kp: float = 10000.0
    gripper_kd: float = 60.0
    gripper_force: float = 80.0
    command_timeout: float = 0.25
    #: Finger speed (m/s) the gripper's position target moves at: the fingers meet an object
    #: gently (the SDK's URDF gives 0.05 m/s for the real fingers; this closes in 0.5 s).
    gripper_speed: float = 0.1
    #: Wheel acceleration limit (rad/s²; the SDK's URDF: 3.14): the wheel drivers ramp the
    #: commanded wheel speed, so a jumpy command does not rock the base on its casters.
    wheel_acceleration: float = 3.14

    def __post_init__(self) -> None:
        for name in (
            "max_lead", "gripper_kp", "gripper_kd", "gripper_force", "command_timeout", "gripper_speed", "wheel_acceleration",
        ):  # fmt: skip
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"ActuationGains.{name} must be finite and > 0, got {value}")


def _actuator_for_joint(model: mujoco.MjModel, joint_id: int) -> int:
    for a in range(model.nu):
        if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT and model.actuator_trnid[a, 0] == joint_id:
            return a
    raise ValueError(f"no actuator drives joint {model.joint(joint_id).name}")


class JointVelocityActuation:
    """Turns a JointCommand into MuJoCo controls, one physics step at a time."""

    def __init__(self, model: mujoco.MjModel, gains: ActuationGains | None = None) -> None:
        self.model = model
        self.gains = gains or ActuationGains()
        jids = [model.joint(n).id for n in rm.ACTUATED_JOINTS]
        self.arm_qpos = np.array([model.jnt_qposadr[j] for j in jids])
        self.arm_dof = np.array([model.jnt_dofadr[j] for j in jids])
        self.arm_act = np.array([_actuator_for_joint(model, j) for j in jids])
        self.arm_ctrl_lo = model.actuator_ctrlrange[self.arm_act, 0].copy()
        self.arm_ctrl_hi = model.actuator_ctrlrange[self.arm_act, 1].copy()
        # Velocity feed-forward gain: the actuator's derivative gain (force = kp·(ctrl - q) -
        # kv·q̇, kv = -biasprm[2]) plus the joint's viscous damping both oppose the motion.
        self.arm_ff = -model.actuator_biasprm[self.arm_act, 2] + model.dof_damping[self.arm_dof]
        self.wheel_act = np.array([_actuator_for_joint(model, model.joint(n).id) for n in rm.WHEEL_JOINTS])
        self.v_max = np.array([rm.JOINT_VELOCITY_LIMITS[n] for n in rm.ACTUATED_JOINTS + rm.WHEEL_JOINTS])
        # The driven finger of each hand (left, right) and the joint coordinate of "open".
        self.grip_act: list[int] = []
        self.grip_qpos: list[int] = []
        self.grip_dof: list[int] = []
        self.grip_open: list[float] = []
        for side in ("l", "r"):
            for finger in (f"gripper_finger_{side}1", f"gripper_finger_{side}2"):
                jid = model.joint(finger).id
                try:
                    act = _actuator_for_joint(model, jid)
                except ValueError:
                    continue
                self.grip_act.append(act)
                self.grip_qpos.append(int(model.jnt_qposadr[jid]))
                self.grip_dof.append(int(model.jnt_dofadr[jid]))
                lo, hi = model.jnt_range[jid]
                self.grip_open.append(float(lo if abs(lo) > abs(hi) else hi))
                break
        if len(self.grip_act) != 2:
            raise ValueError("model lacks a motor on one finger of each gripper")
        self._neg_v_max = -self.v_max
        self._n_arm = len(self.arm_act)
        self.q_ref = np.zeros(len(jids))
        self.grip_ref = np.array(self.grip_open)
        self.wheel_ref = np.zeros(len(self.wheel_act))
        self._since_command = 0.0
        # what a stale command decays to (zero velocities): the same for every command
        self._stale = self._derive(np.zeros(N_VELOCITY))
        self._set_command(JointCommand.hold())

    def reset(self, data: mujoco.MjData, gripper: Sequence[float] = (0.0, 0.0)) -> None:
        """Hold the current pose: q_ref = q, zero velocities, the given gripper commands."""
        self.q_ref = data.qpos[self.arm_qpos].copy()
        self._set_command(JointCommand.hold(gripper))
        self.wheel_ref = np.zeros(len(self.wheel_act))
        # Start the finger targets at the commanded opening (an episode may start holding something).
        self.grip_ref = np.array(self._grip_goal)
        data.ctrl[self.arm_act] = self.q_ref

    def set_command(self, command: JointCommand) -> None:
        self._set_command(command)

    def _set_command(self, command: JointCommand) -> None:
        """Take ``command`` and what `apply` derives from it alone, once (it runs 500 times a
        second, a command changes at most 100 times): the clipped velocities, their feed-forward
        and the fingers' goals, the same float operations as per step (the same bits)."""
        self.command = command
        self._since_command = 0.0
        self._live = self._derive(command.velocity)
        self._grip_goal = [q_open * (1.0 - g) for q_open, g in zip(self.grip_open, command.gripper.tolist())]

    def _derive(self, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(v_arm, (kv + d)·v_arm, v_wheels) of a velocity command, clipped to ±v_max."""
        v = np.minimum(np.maximum(velocity, self._neg_v_max), self.v_max)
        v_arm = v[: self._n_arm]
        return v_arm, self.arm_ff * v_arm, v[self._n_arm :]

    def gripper_state(self, data: mujoco.MjData) -> np.ndarray:
        """Measured closure (left, right) ∈ [0, 1]: 1 - opening / FINGER_TRAVEL."""
        opening = np.array([data.qpos[a] / o for a, o in zip(self.grip_qpos, self.grip_open)])
        return np.clip(1.0 - opening, 0.0, 1.0)

    def apply(self, data: mujoco.MjData, h: float) -> None:
        """Write ctrl and qfrc_applied for the next physics step of length h."""
        self._since_command += h
        # stale command: hold still (zero velocities; the grippers keep their goal)
        v_arm, arm_ff_v, v_wheel = self._stale if self._since_command > self.gains.command_timeout else self._live
        # This runs every physics step (500 Hz): what depends on the command alone is derived once
        # (`_set_command`), np.minimum(np.maximum(·)) is np.clip without its dispatch overhead,
        # MjData's arrays are fetched once, and the grippers' scalar arithmetic is on Python floats
        # (the same float64 operations as on NumPy scalars, at a fraction of the cost).
        qpos, qvel, ctrl, qfrc = data.qpos, data.qvel, data.ctrl, data.qfrc_applied
        q = qpos[self.arm_qpos]
        ref = self.q_ref + h * v_arm
        ref = np.minimum(np.maximum(ref, q - self.gains.max_lead), q + self.gains.max_lead)
        self.q_ref = np.minimum(np.maximum(ref, self.arm_ctrl_lo), self.arm_ctrl_hi)
        ctrl[self.arm_act] = self.q_ref
        qfrc[:] = 0.0
        qfrc[self.arm_dof] = data.qfrc_bias[self.arm_dof] + arm_ff_v * (self.q_ref == ref)
        dv = self.gains.wheel_acceleration * h
        self.wheel_ref = self.wheel_ref + np.minimum(np.maximum(v_wheel - self.wheel_ref, -dv), dv)
        ctrl[self.wheel_act] = self.wheel_ref
        step = self.gains.gripper_speed * h
        kp, kd, limit = self.gains.gripper_kp, self.gains.gripper_kd, self.gains.gripper_force
        grip_ref = self.grip_ref
        for k, (act, qadr, dof) in enumerate(zip(self.grip_act, self.grip_qpos, self.grip_dof)):
            r_k = float(grip_ref[k])
            r = r_k + min(max(self._grip_goal[k] - r_k, -step), step)
            grip_ref[k] = r
            force = kp * (r - float(qpos[qadr])) - kd * float(qvel[dof])
            ctrl[act] = min(max(force, -limit), limit)
