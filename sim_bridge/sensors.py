"""The external wrench on each hand, as a calibrated wrist F/T sensor reports it.

W = (f, τ): the sum over every contact between a hand body (``link_*_arm_6`` and its subtree:
EE body, fingers) and anything that is not part of the same hand, of the force the other body
exerts on the hand, and its moment about the tool centre p_ee:

    f_w = Σ_c F_c,   τ_w = Σ_c (x_c - p_ee) × F_c,   f = Rᵀ f_w,  τ = Rᵀ τ_w   (R = R_world_ee)

Built from contacts, it excludes the hand's own weight and inertia by construction, which is
what the gravity compensation ("calibration") of a real sensor aims for; the raw readings of
the MuJoCo force/torque sensors at ``*_wrist_ft`` (weight included) are available separately.
"""

from __future__ import annotations

import mujoco
import numpy as np

from mof_core import robot_model as rm


def subtree_bodies(model: mujoco.MjModel, root: str) -> frozenset[int]:
    """Ids of ``root`` and every body below it."""
    root_id = model.body(root).id
    ids = {root_id}
    for b in range(root_id + 1, model.nbody):
        parent = int(model.body_parentid[b])
        if parent in ids:
            ids.add(b)
    return frozenset(ids)


class HandWrench:
    """External wrench on the left and right hands, in their EE frames."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.hands = {side: subtree_bodies(model, ee.parent_body) for side, ee in rm.EE_FRAMES.items()}
        self.sites = {side: model.site(ee.name).id for side, ee in rm.EE_FRAMES.items()}
        self._f6 = np.zeros(6)
        # Per body: whether it belongs to each hand (selects the hand's contacts without a Python
        # loop over every contact of the scene; the robot's wheels and the objects on the table
        # make most of them).
        self._in_hand = {side: np.isin(np.arange(model.nbody), sorted(bodies)) for side, bodies in self.hands.items()}

    def compute(self, data: mujoco.MjData, side: str) -> tuple[np.ndarray, np.ndarray]:
        """(force (3,) N, torque (3,) N·m about the tool centre), both in the EE frame."""
        if data.ncon == 0:
            return np.zeros(3), np.zeros(3)
        geom_body = self.model.geom_bodyid
        return self._hand_wrench(data, side, geom_body[data.contact.geom1], geom_body[data.contact.geom2])

    def compute_both(self, data: mujoco.MjData) -> np.ndarray:
        """[f_left, τ_left, f_right, τ_right] (12,), as `compute` per hand, the contacts' bodies
        read once (what the closed loop reads every control cycle)."""
        out = np.zeros(12)
        if data.ncon == 0:
            return out
        geom_body = self.model.geom_bodyid
        body1, body2 = geom_body[data.contact.geom1], geom_body[data.contact.geom2]
        for k, side in enumerate(("left", "right")):
            out[6 * k : 6 * k + 3], out[6 * k + 3 : 6 * k + 6] = self._hand_wrench(data, side, body1, body2)
        return out

    def _hand_wrench(self, data: mujoco.MjData, side: str, body1: np.ndarray, body2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The wrench on one hand from the contacts whose geoms belong to bodies body1/body2."""
        site = self.sites[side]
        p_ee = data.site_xpos[site]
        rot = data.site_xmat[site].reshape(3, 3)
        force = np.zeros(3)
        torque = np.zeros(3)
        in_hand = self._in_hand[side]
        first = in_hand[body1]
        second = in_hand[body2]
        for k in np.flatnonzero(first != second):  # contacts between the hand and anything else
            i = int(k)
            in1 = bool(first[i])
            contact = data.contact[i]
            mujoco.mj_contactForce(self.model, data, i, self._f6)
            frame = contact.frame.reshape(3, 3)
            # The contact force acts on geom2 along +frame (normal from geom1 to geom2).
            f_world = frame.T @ self._f6[:3]
            t_world = frame.T @ self._f6[3:]
            if in1:
                f_world, t_world = -f_world, -t_world
            force += f_world
            torque += _cross3(contact.pos - p_ee, f_world) + t_world
        return rot.T @ force, rot.T @ torque


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b for two 3-vectors: np.cross's products and differences in its order (the same
    bits), without its axis handling, which cost ~30 µs a call: this runs for every hand contact
    twice per control cycle (with np.cross: ~7 % of a closed-loop episode's CPU time)."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))
