"""pouring: pick two mugs, pour a cube from the right mug into the left, put both down upright.

Modelled on the paper's real pouring task. Two hollow mugs with a flat handle each (the right
mug's handle faces the right hand, -y; the left mug's +y) stand on a table ahead; a cube lies in
the right mug. The robot drives to the table, grasps both handles top-down, lifts, holds the left
mug low and just behind the right one, tips the right mug backwards (about the axis through its
handle, 115°) so the cube falls into the left mug, tips it back, puts both mugs down where they
were and lets go. Randomized from the seed: the distance to drive D ∈ [0.2, 0.45] m, each mug's
position (±0.02 m) and yaw (±0.12 rad), and the mugs' colour pair.
Success: the cube is inside the left mug; both mugs stand upright (tilt < 15°) on the table; no
finger touches either mug.
Objects observed: both mugs (frames at their bottom centres), the cube and the table (the centre
of its top; the distance to drive is random and only the table's pose tells it). The script
reads the drive distance from the table's pose and puts the mugs down where it picked them up.
"""

from __future__ import annotations

from typing import ClassVar

import mujoco
import numpy as np

from mof_core import robot_model as rm
from sim_bridge.sensors import subtree_bodies
from sim_bridge.tasks.base import (
    TABLE_HEIGHT,
    TABLE_SIZE,
    Task,
    add_table,
    bodies_in_contact,
    body_pose,
    drive_distance,
    drive_waypoint,
    invert_pose,
    pose,
    set_free_body,
    tilt_angle,
    yaw_rotation,
)
from sim_bridge.tasks.plan import Phase, Waypoint, WorldView

ROBOT_CLEARANCE = 0.36
#: Outer radius of each mug: the left (receiving) mug is the wider one.
MUG_OUTER = {"mug_left": 0.046, "mug_right": 0.034}
MUG_WALL = 0.008
MUG_HEIGHT = 0.095
MUG_BASE = 0.015
N_WALL = 12
#: Handle: a flat fin, thin along the mug's x (the fingers' closing axis), reaching out along y.
HANDLE_HALF = (0.008, 0.03, 0.03)
HANDLE_REACH = 0.046
#: Tool centre in the mug frame when holding the handle (pads cover its upper 6 cm).
GRASP_HEIGHT = MUG_HEIGHT - 0.033
CUBE_HALF = 0.01
TOP_DOWN = np.diag([1.0, -1.0, -1.0])
COLOURS = ((0.95, 0.8, 0.1, 1.0), (0.5, 0.5, 0.5, 1.0), (0.2, 0.4, 0.9, 1.0), (0.6, 0.3, 0.75, 1.0))
COLOUR_PAIRS = ((0, 1), (0, 2), (1, 2))
#: Pour configuration in the base frame: the right mug's bottom centre, and the left mug's.
POUR_RIGHT = np.array([0.56, -0.06, 1.00])
#: (The left mug 16 cm below the right one's bottom: 4 cm lower than first tried, which keeps the
#: left forearm further below the tipped right mug; at 0.86 m 2 of 30 demos peaked at 61-62 N.)
POUR_LEFT = np.array([0.50, -0.06, 0.84])
#: Tip of the right mug about its back rim. Tipped further (135°; 120° on some seeds), its body
#: swings back over the left forearm (link_left_arm_5), which holds the left mug's handle just
#: behind it, and presses on it with 55-120 N; at 115° the cube still slides out (from ~105°).
POUR_ANGLE = np.deg2rad(-115.0)


def _handle_side(name: str) -> float:
    return -1.0 if name == "mug_right" else 1.0


class Pouring(Task):
    name: ClassVar[str] = "pouring"
    fixed_base: ClassVar[bool] = False
    time_limit: ClassVar[float] = 26.0
    mug_names: ClassVar[tuple[str, str]] = ("mug_left", "mug_right")
    objects: ClassVar[tuple[str, ...]] = ("mug_left", "mug_right", "cube", "table")

    def build(self, spec: mujoco.MjSpec) -> None:
        table = spec.worldbody.add_body(name="table_mount", mocap=True, pos=[ROBOT_CLEARANCE + 0.4 + TABLE_SIZE[0] / 2, 0, 0])
        add_table(table, "table", (0.0, 0.0), TABLE_SIZE[0], TABLE_SIZE[1], TABLE_HEIGHT)
        for name in self.mug_names:
            body = spec.worldbody.add_body(name=name, pos=[0.6, 0.2 * _handle_side(name), TABLE_HEIGHT])
            body.add_freejoint(name=f"{name}_free")
            rgba = list(COLOURS[0])
            outer = MUG_OUTER[name]
            body.add_geom(
                name=f"{name}_base", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[outer, MUG_BASE / 2, 0],
                pos=[0, 0, MUG_BASE / 2], mass=0.05, rgba=rgba, friction=[0.25, 0.005, 0.0001],
            )  # fmt: skip
            r = outer - MUG_WALL / 2
            half_width = r * np.tan(np.pi / N_WALL) + 0.001
            for k in range(N_WALL):
                a = 2 * np.pi * k / N_WALL
                quat = np.zeros(4)
                mujoco.mju_mat2Quat(quat, yaw_rotation(a).reshape(9))
                body.add_geom(
                    name=f"{name}_wall{k}", type=mujoco.mjtGeom.mjGEOM_BOX,
                    size=[MUG_WALL / 2, half_width, (MUG_HEIGHT - MUG_BASE) / 2],
                    pos=[r * np.cos(a), r * np.sin(a), MUG_BASE + (MUG_HEIGHT - MUG_BASE) / 2], quat=quat.tolist(),
                    mass=0.008, rgba=rgba, friction=[0.25, 0.005, 0.0001],
                )  # fmt: skip
            body.add_geom(
                name=f"{name}_handle", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(HANDLE_HALF),
                pos=[0.0, _handle_side(name) * (outer + HANDLE_REACH), MUG_HEIGHT - HANDLE_HALF[2]], mass=0.02, rgba=rgba,
                friction=[1.5, 0.02, 0.002], condim=4,
            )  # fmt: skip
        cube = spec.worldbody.add_body(name="cube", pos=[0.6, -0.2, TABLE_HEIGHT + 0.02])
        cube.add_freejoint(name="cube_free")
        cube.add_geom(
            name="cube_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[CUBE_HALF] * 3, mass=0.02,
            rgba=[0.9, 0.1, 0.1, 1.0], friction=[0.25, 0.005, 0.0001],
            # A light cube falling ~20 cm (2 m/s) into the mug: the stiffest contact MuJoCo allows
            # at this step (time constant 2·dt), critically damped and detected 5 mm early, so it
            # neither sinks through the mug's base nor bounces out.
            priority=1, solref=[0.004, 1.0], margin=0.005,
        )  # fmt: skip

    def bind(self, model: mujoco.MjModel) -> None:
        super().bind(model)
        self.table_mocap = int(model.body("table_mount").mocapid[0])
        self.mug_geoms = {
            n: [g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body(n).id] for n in self.mug_names
        }
        self.hand_bodies = subtree_bodies(model, rm.EE_FRAMES["left"].parent_body) | subtree_bodies(
            model, rm.EE_FRAMES["right"].parent_body
        )
        self.mug_bodies = frozenset(model.body(n).id for n in self.mug_names)

    def randomize(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        near_edge = ROBOT_CLEARANCE + float(rng.uniform(0.2, 0.45))
        data.mocap_pos[self.table_mocap] = [near_edge + TABLE_SIZE[0] / 2, 0.0, 0.0]
        pair = COLOUR_PAIRS[int(rng.integers(len(COLOUR_PAIRS)))]
        rest: dict[str, np.ndarray] = {}
        for name, colour in zip(("mug_right", "mug_left"), pair):
            for g in self.mug_geoms[name]:
                model.geom_rgba[g] = COLOURS[colour]
            side = _handle_side(name)
            pos = np.array([near_edge + 0.14, side * 0.15, TABLE_HEIGHT]) + np.append(rng.uniform(-0.02, 0.02, 2), 0.0)
            rot = yaw_rotation(rng.uniform(-0.12, 0.12))
            set_free_body(model, data, name, pos + np.array([0, 0, 0.0005]), rot)
            rest[name] = pose(rot, pos)
        right = rest["mug_right"]
        set_free_body(model, data, "cube", right[:3, 3] + np.array([0, 0, MUG_BASE + CUBE_HALF + 0.001]), right[:3, :3])

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        mugs = {n: body_pose(model, data, n) for n in self.mug_names}
        for mug in mugs.values():
            if tilt_angle(mug[:3, :3]) > np.deg2rad(15.0) or abs(mug[2, 3] - TABLE_HEIGHT) > 0.02:
                return False
        cube = body_pose(model, data, "cube")[:3, 3]
        local = np.linalg.inv(mugs["mug_left"]) @ np.append(cube, 1.0)
        inside = np.linalg.norm(local[:2]) < MUG_OUTER["mug_left"] - MUG_WALL and 0.0 < local[2] < MUG_HEIGHT
        released = not bodies_in_contact(model, data, self.mug_bodies, self.hand_bodies)
        return bool(inside and released)

    @staticmethod
    def grasp_in_mug(name: str) -> np.ndarray:
        return pose(TOP_DOWN, [0.0, _handle_side(name) * (MUG_OUTER[name] + HANDLE_REACH), GRASP_HEIGHT])

    def phases(self) -> list[Phase]:
        #: Where each mug stood when the grasp was planned: put_down returns it there.
        picked: dict[str, np.ndarray] = {}

        def drive(view: WorldView) -> list[Waypoint]:
            return [drive_waypoint(drive_distance(view, ROBOT_CLEARANCE), (0.0, 0.0))]

        def grasp(view: WorldView) -> list[Waypoint]:
            mugs = {n: view.object_pose(n) for n in self.mug_names}
            picked.update(mugs)
            at = {n: mugs[n] @ self.grasp_in_mug(n) for n in self.mug_names}
            above = {n: t.copy() for n, t in at.items()}
            lifted = {n: t.copy() for n, t in at.items()}
            for n in self.mug_names:
                above[n][2, 3] += 0.08
                lifted[n][2, 3] += 0.12
            return [
                Waypoint(2.2, above["mug_left"], above["mug_right"], (0.0, 0.0)),
                Waypoint(1.2, at["mug_left"], at["mug_right"], (0.0, 0.0)),
                Waypoint(0.4, at["mug_left"], at["mug_right"], (0.0, 0.0)),  # come to rest first
                Waypoint(0.8, at["mug_left"], at["mug_right"], (1.0, 1.0)),
                Waypoint(1.2, lifted["mug_left"], lifted["mug_right"], (1.0, 1.0)),
            ]

        def held(view: WorldView) -> dict[str, np.ndarray]:
            """Hand poses in the mugs' frames as actually grasped (DexMimicGen: object-centric)."""
            return {n: invert_pose(view.object_pose(n)) @ view.ee_pose_world(s)
                    for n, s in (("mug_left", "left"), ("mug_right", "right"))}  # fmt: skip

        def pour(view: WorldView) -> list[Waypoint]:
            base = view.base_pose()
            in_hand = held(view)
            left_mug = base @ pose(np.eye(3), POUR_LEFT)
            right_mug = base @ pose(np.eye(3), POUR_RIGHT)
            left_hand = left_mug @ in_hand["mug_left"]
            # The pivot: the right mug's back rim (towards the robot), on the mug's x-z plane.
            pivot = right_mug @ np.array([-MUG_OUTER["mug_right"], 0.0, MUG_HEIGHT, 1.0])
            steps = []
            for frac in (0.4, 0.7, 1.0):
                tilt = pose(_rot_y(frac * POUR_ANGLE))
                about = pose(None, pivot[:3]) @ tilt @ pose(None, -pivot[:3])
                steps.append(about @ right_mug @ in_hand["mug_right"])
            right_start = right_mug @ in_hand["mug_right"]
            # The right mug rises to its pour height first, so that it passes over the left
            # mug (the two cross on the way; level, they collide with ~100 N).
            right_now = view.object_pose("mug_right")
            right_now[2, 3] = right_mug[2, 3]
            return [
                Waypoint(1.2, None, right_now @ in_hand["mug_right"], (1.0, 1.0)),
                Waypoint(2.0, left_hand, right_start, (1.0, 1.0)),
                Waypoint(0.8, left_hand, steps[0], (1.0, 1.0)),
                Waypoint(0.8, left_hand, steps[1], (1.0, 1.0)),
                # Slowly through the angle where the cube starts to slide, so it drops short.
                Waypoint(1.6, left_hand, steps[2], (1.0, 1.0)),
                Waypoint(1.0, left_hand, steps[2], (1.0, 1.0)),
                Waypoint(1.6, left_hand, right_start, (1.0, 1.0)),
            ]

        def put_down(view: WorldView) -> list[Waypoint]:
            in_hand = held(view)
            at, above, retreat = {}, {}, {}
            for n in self.mug_names:
                # Where it was picked up (in a plan previewed before the grasp: where it is).
                spot = picked[n].copy() if n in picked else view.object_pose(n)
                spot[2, 3] += 0.006
                at[n] = spot @ in_hand[n]
                above[n] = at[n].copy()
                above[n][2, 3] += 0.10
                retreat[n] = at[n].copy()
                retreat[n][2, 3] += 0.12
            return [
                Waypoint(2.4, above["mug_left"], above["mug_right"], (1.0, 1.0)),
                Waypoint(1.2, at["mug_left"], at["mug_right"], (1.0, 1.0)),
                Waypoint(0.8, at["mug_left"], at["mug_right"], (0.0, 0.0)),
                Waypoint(1.2, retreat["mug_left"], retreat["mug_right"], (0.0, 0.0)),
            ]

        return [drive, grasp, pour, put_down]


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
