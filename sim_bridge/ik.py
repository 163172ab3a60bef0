"""Direct damped-least-squares IK on MuJoCo site Jacobians (the scripted demos' tracker).

For a set of tool-centre sites with world targets (p*, R*), the stacked task error is

    e = [p* - p ; log(R* Rᵀ)^∨]  (world frame, 6 per site)

and the joint velocity over the chosen dofs is the damped least-squares solution

    q̇ = Jᵀ (J Jᵀ + λ² I)⁻¹ (K e + ẋ_ff - J_o q̇_o)

with J the stacked 6×n site Jacobians (mj_jacSite: linear and angular rows, world frame) and
J_o q̇_o the sites' velocity from dofs the IK does not drive but that move anyway (the mobile
base): without it a driving base would be counted twice.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import mujoco
import numpy as np

from mof_core.rotation import matrix_to_axis_angle  # log: SO(3) → rotation vector, |ω| ≤ π


def pose_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """6-vector [Δp ; log(R* Rᵀ)] in the world frame between two 4x4 poses."""
    return np.concatenate([target[:3, 3] - current[:3, 3], matrix_to_axis_angle(target[:3, :3] @ current[:3, :3].T)])


def site_pose(data: mujoco.MjData, site_id: int) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = data.site_xmat[site_id].reshape(3, 3)
    pose[:3, 3] = data.site_xpos[site_id]
    return pose


class DampedLeastSquaresIK:
    """Velocity IK for some sites over a subset of dofs (e.g. the 14 arm joints)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        sites: Sequence[str],
        dofs: Sequence[int],
        damping: float = 0.05,
        gain: float = 4.0,
        rotation_weight: float = 0.5,
    ) -> None:
        if damping <= 0 or gain <= 0 or rotation_weight <= 0:
            raise ValueError("DampedLeastSquaresIK: damping, gain and rotation_weight must be > 0")
        self.model = model
        self.site_ids = {name: model.site(name).id for name in sites}
        self.dofs = np.asarray(dofs, dtype=int)
        self.damping = damping
        self.gain = gain
        self.rotation_weight = rotation_weight
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))

    def velocity(
        self,
        data: mujoco.MjData,
        targets: Mapping[str, np.ndarray],
        feedforward: Mapping[str, np.ndarray] | None = None,
        other_dofs: Sequence[int] = (),
    ) -> np.ndarray:
        """Joint velocities over ``dofs`` (rad/s) that drive each site to its target;
        ``other_dofs`` move on their own (their current velocity is compensated)."""
        other = np.asarray(other_dofs, dtype=int)
        rows: list[np.ndarray] = []
        errs: list[np.ndarray] = []
        w = np.array([1.0, 1.0, 1.0] + [self.rotation_weight] * 3)
        for name, target in targets.items():
            sid = self.site_ids[name]
            mujoco.mj_jacSite(self.model, data, self._jp, self._jr, sid)
            rows.append(w[:, None] * np.vstack([self._jp[:, self.dofs], self._jr[:, self.dofs]]))
            e = self.gain * pose_error(np.asarray(target), site_pose(data, sid))
            if feedforward is not None and name in feedforward:
                e = e + np.asarray(feedforward[name])
            if other.size:
                e = e - np.concatenate([self._jp[:, other] @ data.qvel[other], self._jr[:, other] @ data.qvel[other]])
            errs.append(w * e)
        jac = np.vstack(rows)
        err = np.concatenate(errs)
        jjt = jac @ jac.T + (self.damping**2) * np.eye(jac.shape[0])
        return jac.T @ np.linalg.solve(jjt, err)

    def solve_position(
        self,
        data: mujoco.MjData,
        targets: Mapping[str, np.ndarray],
        qpos_adr: Sequence[int],
        iterations: int = 200,
        tol: float = 1e-5,
        limits: np.ndarray | None = None,
    ) -> float:
        """Move data.qpos[qpos_adr] (hinge joints of ``dofs``) onto the targets by iterating the
        velocity law on kinematics only; returns the final max error norm."""
        adr = np.asarray(qpos_adr, dtype=int)
        err = np.inf
        for _ in range(iterations):
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_comPos(self.model, data)
            err = max(
                float(np.linalg.norm(pose_error(np.asarray(t), site_pose(data, self.site_ids[n])))) for n, t in targets.items()
            )
            if err < tol:
                break
            dq = self.velocity(data, targets) / self.gain
            data.qpos[adr] += dq
            if limits is not None:
                data.qpos[adr] = np.clip(data.qpos[adr], limits[:, 0], limits[:, 1])
        mujoco.mj_kinematics(self.model, data)
        return err
