"""Proprioception from joint states: EE poses in the base frame, gripper state, joint positions.

The policy's low-dimensional observation keys (`docs/interfaces.md`) are computed from what the
robot publishes, never from simulator internals, so the same code runs on the real robot:

- ``ee_left`` / ``ee_right`` (4x4): forward kinematics with Pinocchio of the RB-Y1 model
  (`mof_core.robot_model.build_pinocchio_model`) with the free base joint at the identity, so
  ``oMf(ee)`` *is* ``ᵇT_ee``, the tool-centre pose in the base frame.
- ``gripper`` (2,): per hand, left then right (the action layout's order), the measured closure
  ``g = 1 − clip(|q_f| / FINGER_TRAVEL, 0, 1)`` of the hand's motor-driven finger f (0 open,
  1 closed: the convention of the gripper command of /wbc/joint_command). The driven finger is
  the one the simulator measures too (`sim_bridge.actuation`): the second finger is coupled by an
  equality constraint that yields under load, so only the driven one tells the command's effect.
- ``joint_pos`` (22,): positions of ``ACTUATED_JOINTS`` (torso, right arm, left arm, head).
- ``base_pose`` (4x4): the odometry pose as given (base in odom).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from mof_core import robot_model as rm

if TYPE_CHECKING:  # pragma: no cover
    import pinocchio as pin

#: joints whose positions the proprioception needs from /joint_states (wheels are not needed).
REQUIRED_JOINTS: tuple[str, ...] = rm.ACTUATED_JOINTS + rm.GRIPPER_JOINTS
#: the motor-driven finger of each hand in the RB-Y1 model (the MJCF's finger motors).
DRIVEN_FINGERS: dict[str, str] = {"left": "gripper_finger_l1", "right": "gripper_finger_r2"}


def gripper_closure(finger_position: np.ndarray) -> np.ndarray:
    """Slide position(s) of a driven finger → closure in [0, 1] (0 open, 1 closed).

    A finger slides ``FINGER_TRAVEL`` from closed (0) to open (the sign differs per finger), so
    the opening is ``|q| / FINGER_TRAVEL``.
    """
    q = np.asarray(finger_position, dtype=np.float64)
    return 1.0 - np.clip(np.abs(q) / rm.FINGER_TRAVEL, 0.0, 1.0)


class ProprioceptionModel:
    """Forward kinematics of the RB-Y1 for the policy's observation (see module doc)."""

    def __init__(self, model_path: str | None = None, model: pin.Model | None = None) -> None:
        import pinocchio as pin

        self._pin = pin
        self.model = model if model is not None else rm.build_pinocchio_model(model_path)
        self.data = self.model.createData()
        self._ee_ids = {side: self.model.getFrameId(spec.name) for side, spec in rm.EE_FRAMES.items()}
        # Pinocchio q index of every required joint (1-DoF joints: one q each).
        self._q_index = {}
        for name in REQUIRED_JOINTS:
            if not self.model.existJointName(name):
                raise ValueError(f"robot model has no joint {name!r}")
            self._q_index[name] = int(self.model.idx_qs[self.model.getJointId(name)])
        self._q = pin.neutral(self.model)

    def ee_poses(self, joint_names: Sequence[str], positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ᵇT_left_ee, ᵇT_right_ee) for one joint configuration given by name."""
        q = self._q.copy()
        lookup = dict(zip(joint_names, np.asarray(positions, dtype=np.float64), strict=True))
        missing = [n for n in REQUIRED_JOINTS if n not in lookup]
        if missing:
            raise ValueError(f"joint positions lack joints {missing}")
        for name, idx in self._q_index.items():
            q[idx] = lookup[name]
        # base at the identity (free joint quaternion x, y, z, w = 0, 0, 0, 1): oMf = base_T_ee
        q[:7] = [0, 0, 0, 0, 0, 0, 1]
        self._pin.framesForwardKinematics(self.model, self.data, q)
        return (
            np.array(self.data.oMf[self._ee_ids["left"]].homogeneous),
            np.array(self.data.oMf[self._ee_ids["right"]].homogeneous),
        )

    def observation(
        self, joint_names: Sequence[str], joint_positions: np.ndarray, base_poses: np.ndarray
    ) -> dict[str, np.ndarray]:
        """Observation keys for T steps: ``joint_positions`` (T, n) by ``joint_names``, ``base_poses`` (T, 4, 4).

        Returns float32 ``ee_left``, ``ee_right`` (T, 4, 4), ``gripper`` (T, 2), ``joint_pos``
        (T, 22), ``base_pose`` (T, 4, 4).
        """
        jp = np.asarray(joint_positions, dtype=np.float64)
        bp = np.asarray(base_poses, dtype=np.float64)
        if jp.ndim != 2 or jp.shape[1] != len(joint_names):
            raise ValueError(f"joint_positions must be (T, {len(joint_names)}), got {jp.shape}")
        if bp.shape != (jp.shape[0], 4, 4):
            raise ValueError(f"base_poses must be ({jp.shape[0]}, 4, 4), got {bp.shape}")
        index = {n: i for i, n in enumerate(joint_names)}
        missing = [n for n in REQUIRED_JOINTS if n not in index]
        if missing:
            raise ValueError(f"joint states lack joints {missing}")
        left, right = zip(*(self.ee_poses(joint_names, row) for row in jp), strict=True)
        fingers_l = jp[:, index[DRIVEN_FINGERS["left"]]]
        fingers_r = jp[:, index[DRIVEN_FINGERS["right"]]]
        return {
            "ee_left": np.stack(left).astype(np.float32),
            "ee_right": np.stack(right).astype(np.float32),
            "gripper": np.stack([gripper_closure(fingers_l), gripper_closure(fingers_r)], axis=1).astype(np.float32),
            "joint_pos": jp[:, [index[n] for n in rm.ACTUATED_JOINTS]].astype(np.float32),
            "base_pose": bp.astype(np.float32),
        }
