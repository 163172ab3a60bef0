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
        # Per body: whether it belongs to each hand (selects the hand's contacts without a Python
        # loop over every contact of the scene; the robot's wheels and the objects on the table
        # make most of them).
        self._in_hand = {side: np.isin(np.arange(model.nbody), sorted(bodies)) for side, bodies in self.hands.items()}

    def compute(self, data: mujoco.MjData, side: str) -> tuple[np.ndarray, np.ndarray]:
        """(force (3,) N, torque (3,) N·m about the tool centre), both in the EE frame."""
        if data.ncon == 0:
            return np.zeros(3), np.zeros(3)
        geom_body = self.model.geom_bodyid
        contacts = data.contact
        return self._hand_wrench(data, side, geom_body[contacts.geom1], geom_body[contacts.geom2], contacts.frame, contacts.pos)

    def compute_both(self, data: mujoco.MjData) -> np.ndarray:
        """[f_left, τ_left, f_right, τ_right] (12,), as `compute` per hand, the contacts read once
        (what the closed loop reads every control cycle)."""
        out = np.zeros(12)
        if data.ncon == 0:
            return out
        geom_body = self.model.geom_bodyid
        contacts = data.contact
        body1, body2 = geom_body[contacts.geom1], geom_body[contacts.geom2]
        frames, positions = contacts.frame, contacts.pos
        for k, side in enumerate(("left", "right")):
            out[6 * k : 6 * k + 3], out[6 * k + 3 : 6 * k + 6] = self._hand_wrench(data, side, body1, body2, frames, positions)
        return out

    def contacts(self, data: mujoco.MjData, side: str) -> list[tuple[str, str, float]]:
        """What the hand touches: (hand body, other body, |contact force| N summed over the pair's
        contacts), the largest first. Says which part of the hand met what when the guard trips
        (a closed finger landing on a mug, the palm on the table)."""
        if data.ncon == 0:
            return []
        geom_body = self.model.geom_bodyid
        body1, body2 = geom_body[data.contact.geom1], geom_body[data.contact.geom2]
        hand, first = self._hand_contacts(side, body1, body2)
        forces: dict[tuple[int, int], float] = {}
        f6 = np.empty(6)
        for i, hand_is_first in zip(hand.tolist(), first[hand].tolist()):
            mujoco.mj_contactForce(self.model, data, i, f6)
            pair = (int(body1[i]), int(body2[i])) if hand_is_first else (int(body2[i]), int(body1[i]))
            forces[pair] = forces.get(pair, 0.0) + float(np.linalg.norm(f6[:3]))
        ranked = sorted(forces.items(), key=lambda item: -item[1])
        return [(self.model.body(h).name, self.model.body(o).name, f) for (h, o), f in ranked]

    def _hand_contacts(self, side: str, body1: np.ndarray, body2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indices of the contacts between the hand and anything else, whether each contact's
        geom1 is the hand's: over all contacts) for the contacts' bodies body1/body2."""
        in_hand = self._in_hand[side]
        first = in_hand[body1]
        return np.flatnonzero(first != in_hand[body2]), first

    def _hand_wrench(
        self, data: mujoco.MjData, side: str, body1: np.ndarray, body2: np.ndarray, frames: np.ndarray, positions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The wrench on one hand from the contacts whose geoms belong to bodies body1/body2, with
        the contacts' frames (ncon, 9) and positions (ncon, 3) (read as whole arrays: a
        ``data.contact[i]`` struct view costs more than the arithmetic on it)."""
        site = self.sites[side]
        p_ee = data.site_xpos[site]
        rot = data.site_xmat[site].reshape(3, 3)
        hand, first = self._hand_contacts(side, body1, body2)
        if len(hand) == 0:
            return rot.T @ np.zeros(3), rot.T @ np.zeros(3)
        f6 = np.empty((len(hand), 6))
        for row, i in enumerate(hand.tolist()):
            mujoco.mj_contactForce(self.model, data, i, f6[row])
        # The contact force acts on geom2 along +frame (normal from geom1 to geom2): world force
        # and torque Fᵀf per contact (one stacked product), negated where the hand is geom1.
        frame_t = frames[hand].reshape(-1, 3, 3).transpose(0, 2, 1)
        sign = np.where(first[hand], -1.0, 1.0)[:, None]
        f_world = (frame_t @ f6[:, :3, None])[..., 0] * sign
        t_world = (frame_t @ f6[:, 3:, None])[..., 0] * sign
        force = f_world.sum(axis=0)
        torque = (_cross3_rows(positions[hand] - p_ee, f_world) + t_world).sum(axis=0)
        return rot.T @ force, rot.T @ torque


def _cross3_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b row by row for (K, 3) arrays: np.cross's products and differences in its order
    (the same bits), without its axis handling, which cost ~30 µs a call: this runs twice per
    control cycle (with np.cross per contact: ~7 % of a closed-loop episode's CPU time)."""
    # columns (1, 2, 0) and (2, 0, 1): row k is (a1·b2 − a2·b1, a2·b0 − a0·b2, a0·b1 − a1·b0)
    return a[:, _NEXT] * b[:, _AFTER] - a[:, _AFTER] * b[:, _NEXT]


_NEXT = np.array([1, 2, 0])
_AFTER = np.array([2, 0, 1])
