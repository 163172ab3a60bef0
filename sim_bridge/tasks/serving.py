"""serving: drive to a table carrying a plate with a cup, grasp the cup, place it upright.

Modelled on the paper's real serving task. The episode starts with the left hand holding a
plate by an upright tab at its rim, a cup standing on the plate, and a table ahead. The robot
drives forward, the right hand grasps the cup top-down from the plate, places it upright on the
table and lets go. Randomized from the seed: the distance to drive D ∈ [0.25, 0.6] m (the table's
near edge is at x = 0.36 + D), the table's lateral offset ±0.05 m, the cup's position on the plate
(±0.012 m) and the plate's colour.
Success: the cup stands upright (tilt < 15°) on the table top (its bottom within 2 cm of it and
inside the top's outline) and no finger of the right hand touches it.
Objects observed: the cup (frame at its bottom centre), the plate (its centre) and the table (the
centre of its top): the table is there because the distance to drive is random and a policy
that does not see the table could not know it.
The script reads the drive distance from the table's pose in the base frame, places the cup
0.20 m right of the base's midline (the presented plate reaches 0.105 m right of it, so the cup
goes down clear of the rim) and holds the presented plate still for a moment before it plans
the grasp (a grasp planned while the plate still sways aims at a cup that then moves).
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
    set_finger_opening,
    set_free_body,
    tilt_angle,
)
from sim_bridge.tasks.plan import Phase, Waypoint, WorldView, hold_phase

ROBOT_CLEARANCE = 0.36
PLATE_RADIUS = 0.12
PLATE_HALF_HEIGHT = 0.005
#: The upright tab at the plate's rim that the left fingers hold (thin along x, the closing axis).
TAB_HALF = (0.008, 0.025, 0.03)
TAB_Y = 0.125
#: The left tool centre in the plate frame: on the tab, 4 cm above the plate's mid-plane.
PLATE_GRASP = np.array([0.0, TAB_Y, PLATE_HALF_HEIGHT + 0.04])
#: Closure reading of the left gripper on the tab: 1 - (tab half width) / FINGER_TRAVEL.
TAB_CLOSURE = round(1.0 - (TAB_HALF[0] + 0.0003) / 0.05, 3)
#: Cup position on the plate (plate frame, from the plate centre) and its random spread.
CUP_ON_PLATE = np.array([0.0, -0.035])
CUP_SPREAD = 0.01
#: Where the left hand presents the plate to the right hand before the grasp (base frame y);
#: the hands stay ≥ 0.16 m apart, or the forearms (link_*_arm_5) collide.
PRESENT_Y = 0.14
CUP_RADIUS = 0.028
CUP_HALF_HEIGHT = 0.04
#: Tool-centre height above the cup's bottom for a top-down grasp: the pads (tool ±0.03) cover
#: the upper 5.5 cm and the hand housing (from 0.03 above the tool centre) stays 5 mm clear of
#: the rim.
CUP_GRASP_HEIGHT = 2 * CUP_HALF_HEIGHT - 0.025
TOP_DOWN = np.diag([1.0, -1.0, -1.0])
PLATE_COLOURS = ((0.55, 0.3, 0.7, 1.0), (0.2, 0.4, 0.85, 1.0), (0.95, 0.93, 0.85, 1.0))
#: Where the cup goes down: base-frame y, and how far past the table's near edge.
PLACE_Y = -0.20
PLACE_PAST_EDGE = 0.2
#: Base-frame height of the right tool centre while the left hand presents the plate.
RAISED_Z = 1.05
#: How long the presented plate is held still before the cup grasp is planned (s).
SETTLE = 1.0
#: How long the right hand rests on the grasp pose before its fingers close (s). A learned policy
#: closes its fingers early: policies trained on demos with a 0.4 s rest closed while still 3-5 cm
#: above the grasp, the pads landed on the cup's rim and the descending hand pressed cup and plate
#: into the left hand until its wrist torque latched the guard (18 of 20 episodes). A longer rest
#: puts an early closure where the hand already is.
REST_BEFORE_CLOSE = 1.0


class Serving(Task):
    name: ClassVar[str] = "serving"
    fixed_base: ClassVar[bool] = False
    time_limit: ClassVar[float] = 21.0
    initial_gripper: ClassVar[tuple[float, float]] = (TAB_CLOSURE, 0.0)
    objects: ClassVar[tuple[str, ...]] = ("cup", "plate", "table")

    def build(self, spec: mujoco.MjSpec) -> None:
        body = spec.worldbody.add_body(name="table_mount", mocap=True, pos=[ROBOT_CLEARANCE + 0.4 + TABLE_SIZE[0] / 2, 0, 0])
        add_table(body, "table", (0.0, 0.0), TABLE_SIZE[0], TABLE_SIZE[1], TABLE_HEIGHT)
        # The plate rides in the left hand: a body fixed to link_left_arm_6 (the real task's
        # plate rests on the hand) whose rim tab sits between the closed left fingers; what
        # must stay balanced is the cup standing on it.
        left = rm.EE_FRAMES["left"]
        tool_plate = pose(TOP_DOWN.T, TOP_DOWN.T @ -PLATE_GRASP)
        link_plate = left.offset @ tool_plate
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, link_plate[:3, :3].reshape(9))
        plate = spec.body(left.parent_body).add_body(name="plate", pos=link_plate[:3, 3].tolist(), quat=quat.tolist())
        plate.add_geom(
            name="plate_disc", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[PLATE_RADIUS, PLATE_HALF_HEIGHT, 0],
            mass=0.15, rgba=list(PLATE_COLOURS[0]), friction=[1.2, 0.01, 0.001], condim=4,
        )  # fmt: skip
        plate.add_geom(
            name="plate_tab", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(TAB_HALF),
            pos=[0.0, TAB_Y, PLATE_HALF_HEIGHT + TAB_HALF[2]], mass=0.03, rgba=[0.8, 0.8, 0.8, 1.0],
        )  # fmt: skip
        cup = spec.worldbody.add_body(name="cup", pos=[0.5, 0.125, 0.95])
        cup.add_freejoint(name="cup_free")
        cup.add_geom(
            name="cup_body", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[CUP_RADIUS, CUP_HALF_HEIGHT, 0],
            pos=[0, 0, CUP_HALF_HEIGHT], mass=0.12, rgba=[0.95, 0.75, 0.1, 1.0], friction=[1.2, 0.01, 0.001], condim=4,
        )  # fmt: skip

    def bind(self, model: mujoco.MjModel) -> None:
        super().bind(model)
        self.cup_bodies = frozenset({model.body("cup").id})
        self.right_hand = subtree_bodies(model, rm.EE_FRAMES["right"].parent_body)
        self.table_mocap = int(model.body("table_mount").mocapid[0])
        self.plate_geom = model.geom("plate_disc").id

    def randomize(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        drive = float(rng.uniform(0.25, 0.6))
        table_y = float(rng.uniform(-0.05, 0.05))
        data.mocap_pos[self.table_mocap] = [ROBOT_CLEARANCE + drive + TABLE_SIZE[0] / 2, table_y, 0.0]
        model.geom_rgba[self.plate_geom] = PLATE_COLOURS[int(rng.integers(len(PLATE_COLOURS)))]
        mujoco.mj_kinematics(model, data)
        plate = body_pose(model, data, "plate")
        cup_xy = CUP_ON_PLATE + rng.uniform(-CUP_SPREAD, CUP_SPREAD, size=2)
        cup_pos = plate[:3, :3] @ np.array([cup_xy[0], cup_xy[1], PLATE_HALF_HEIGHT + 0.0005]) + plate[:3, 3]
        set_free_body(model, data, "cup", cup_pos, plate[:3, :3])
        set_finger_opening(model, data, "left", TAB_HALF[0] + 0.0003)

    def table_top(self) -> float:
        return TABLE_HEIGHT

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        cup = body_pose(model, data, "cup")
        upright = tilt_angle(cup[:3, :3]) < np.deg2rad(15.0)
        on_table = abs(cup[2, 3] - TABLE_HEIGHT) < 0.02
        centre = data.mocap_pos[self.table_mocap]
        inside = bool(np.all(np.abs(cup[:2, 3] - centre[:2]) < np.array(TABLE_SIZE) / 2 - CUP_RADIUS))
        released = not bodies_in_contact(model, data, self.cup_bodies, self.right_hand)
        return bool(upright and on_table and inside and released)

    def phases(self) -> list[Phase]:
        def drive(view: WorldView) -> list[Waypoint]:
            return [drive_waypoint(drive_distance(view, ROBOT_CLEARANCE), (TAB_CLOSURE, 0.0))]

        def present(view: WorldView) -> list[Waypoint]:
            # Bimanual hand-over: the left hand brings the plate towards the body's midline
            # while the right hand rises clear of it (targets in the base frame, so that a
            # phase resolved a little late aims at the same place).
            base = view.base_pose()
            left_in_base = invert_pose(base) @ view.ee_pose_world("left")
            left_in_base[1, 3] = PRESENT_Y
            raised = invert_pose(base) @ view.ee_pose_world("right")
            raised[2, 3] = RAISED_Z
            return [Waypoint(2.0, base @ left_in_base, base @ raised, (TAB_CLOSURE, 0.0))]

        def grasp(view: WorldView) -> list[Waypoint]:
            cup = view.object_pose("cup")
            at = pose(TOP_DOWN, cup[:3, 3] + np.array([0.0, 0.0, CUP_GRASP_HEIGHT]))
            above = at.copy()
            above[2, 3] += 0.08
            lifted = at.copy()
            lifted[2, 3] += 0.10
            return [
                Waypoint(1.6, None, above, (TAB_CLOSURE, 0.0)),
                Waypoint(1.2, None, at, (TAB_CLOSURE, 0.0)),
                # at rest on the grasp pose for REST_BEFORE_CLOSE before the fingers close
                Waypoint(REST_BEFORE_CLOSE, None, at, (TAB_CLOSURE, 0.0)),
                Waypoint(0.8, None, at, (TAB_CLOSURE, 1.0)),
                Waypoint(1.2, None, lifted, (TAB_CLOSURE, 1.0)),
            ]

        def place(view: WorldView) -> list[Waypoint]:
            base = view.base_pose()
            # A spot on the table PLACE_PAST_EDGE past its near edge, right of the plate.
            table_in_base = invert_pose(base) @ view.object_pose("table")
            near_edge = table_in_base[0, 3] - TABLE_SIZE[0] / 2
            spot = (base @ np.array([near_edge + PLACE_PAST_EDGE, PLACE_Y, table_in_base[2, 3], 1.0]))[:3]
            at = pose(TOP_DOWN, spot + np.array([0.0, 0.0, CUP_GRASP_HEIGHT + 0.008]))
            above = at.copy()
            above[2, 3] += 0.06
            retreat = at.copy()
            retreat[2, 3] += 0.12
            # Over to the spot at carrying height first (clear of the plate), then down.
            over = above.copy()
            over[2, 3] = view.ee_pose_world("right")[2, 3]
            return [
                Waypoint(2.0, None, over, (TAB_CLOSURE, 1.0)),
                Waypoint(1.2, None, above, (TAB_CLOSURE, 1.0)),
                Waypoint(1.2, None, at, (TAB_CLOSURE, 1.0)),
                Waypoint(0.8, None, at, (TAB_CLOSURE, 0.0)),
                Waypoint(1.2, None, retreat, (TAB_CLOSURE, 0.0)),
            ]

        return [drive, present, hold_phase(SETTLE, (TAB_CLOSURE, 0.0)), grasp, place]
