"""lift_tray: the fixed-base bimanual task that trains fast on a CPU.

A tray (a plate with two upright bar handles at its ends) lies on a table in front of the robot.
Both hands grasp a handle top-down and lift the tray level by 0.15 m. Randomized from the seed:
the tray's centre x ∈ [0.50, 0.58] m, y ∈ [-0.04, 0.04] m in front of the base, yaw ∈ ±0.25 rad.
Success: the tray is ≥ 0.08 m above its resting height and tilted < 15°.
Scripted plan (9 s, 45 actions): pre-grasp 0.10 m above each handle, descend, settle, close,
lift, hold. The handles have sprung play on the tray (see `build`).
Objects observed: the tray (its body frame: centre of the plate, x across the handles' thin side).
"""

from __future__ import annotations

from typing import ClassVar

import mujoco
import numpy as np

from sim_bridge.tasks.base import Task, add_table, body_pose, pose, set_free_body, tilt_angle, yaw_rotation
from sim_bridge.tasks.plan import Phase, Waypoint, WorldView, hold_phase

TABLE_HEIGHT = 0.75
TABLE_NEAR_EDGE = 0.36
PLATE_HALF = (0.08, 0.27, 0.006)
HANDLE_HALF = (0.008, 0.04, 0.04)
HANDLE_Y = 0.22
#: Tool-centre height above the plate's top surface when grasping a handle.
GRASP_HEIGHT = 0.058
LIFT = 0.15
#: Tool orientation for a top-down grasp in the tray frame: z down, x along the tray's x (the
#: handles' thin direction, which is the fingers' closing axis).
TOP_DOWN = np.diag([1.0, -1.0, -1.0])


class LiftTray(Task):
    name: ClassVar[str] = "lift_tray"
    fixed_base: ClassVar[bool] = True
    time_limit: ClassVar[float] = 10.0
    success_height: ClassVar[float] = 0.08
    success_tilt: ClassVar[float] = np.deg2rad(15.0)
    objects: ClassVar[tuple[str, ...]] = ("tray",)

    def build(self, spec: mujoco.MjSpec) -> None:
        add_table(spec.worldbody, "table", (TABLE_NEAR_EDGE + 0.3, 0.0), 0.6, 1.0, TABLE_HEIGHT)
        tray = spec.worldbody.add_body(name="tray", pos=[0.55, 0.0, TABLE_HEIGHT + PLATE_HALF[2]])
        tray.add_freejoint(name="tray_free")
        tray.add_geom(
            name="tray_plate", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PLATE_HALF), mass=0.4,
            rgba=[0.2, 0.5, 0.8, 1.0], friction=[1.0, 0.005, 0.0001],
        )  # fmt: skip
        for sign, label in ((1, "left"), (-1, "right")):
            # Each handle sits on the tray with a little sprung play (±30 mm in x and y, ±15 mm in
            # z, ±12° of pitch; 300 N/m springs, so a 3 N pull moves it 1 cm), like a real tray's handles: two hands gripping one rigid object otherwise
            # fight each other through it (or press it into the table) with tens of newtons for
            # millimetres of tracking error.
            handle = tray.add_body(name=f"tray_handle_{label}", pos=[0.0, sign * HANDLE_Y, PLATE_HALF[2] + HANDLE_HALF[2]])
            for axis, kind, limit in (
                ([1, 0, 0], "slide", 0.03), ([0, 1, 0], "slide", 0.03), ([0, 0, 1], "slide", 0.015),
                ([0, 1, 0], "hinge", 0.21),
            ):  # fmt: skip
                handle.add_joint(
                    name=f"tray_handle_{label}_{kind}_{'xyz'[int(np.argmax(axis))]}", axis=axis, range=[-limit, limit],
                    type=mujoco.mjtJoint.mjJNT_SLIDE if kind == "slide" else mujoco.mjtJoint.mjJNT_HINGE,
                    stiffness=[300.0 if kind == "slide" else 3.0, 0.0, 0.0], damping=[8.0 if kind == "slide" else 0.1, 0.0, 0.0],
                    armature=0.001, limited=True,
                )  # fmt: skip
            handle.add_geom(
                name=f"tray_handle_{label}", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(HANDLE_HALF), mass=0.05,
                rgba=[0.9, 0.6, 0.1, 1.0], friction=[1.5, 0.01, 0.001], condim=4,
            )  # fmt: skip

    def randomize(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        x = rng.uniform(0.50, 0.58)
        y = rng.uniform(-0.04, 0.04)
        yaw = rng.uniform(-0.25, 0.25)
        set_free_body(model, data, "tray", np.array([x, y, TABLE_HEIGHT + PLATE_HALF[2] + 0.001]), yaw_rotation(yaw))

    def after_settle(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.rest_height = float(body_pose(model, data, "tray")[2, 3])

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        tray = body_pose(model, data, "tray")
        lifted = tray[2, 3] - self.rest_height
        return bool(lifted >= self.success_height and tilt_angle(tray[:3, :3]) < self.success_tilt)

    def grasp_pose(self, tray: np.ndarray, side: str, above: float = 0.0) -> np.ndarray:
        """Tool-centre target for grasping one handle, from the tray's current pose."""
        sign = 1.0 if side == "left" else -1.0
        local = pose(TOP_DOWN, [0.0, sign * HANDLE_Y, PLATE_HALF[2] + GRASP_HEIGHT + above])
        return tray @ local

    def phases(self) -> list[Phase]:
        def reach(view: WorldView) -> list[Waypoint]:
            tray = view.object_pose("tray")
            pre = {s: self.grasp_pose(tray, s, above=0.10) for s in ("left", "right")}
            at = {s: self.grasp_pose(tray, s) for s in ("left", "right")}
            return [
                Waypoint(2.6, pre["left"], pre["right"], (0.0, 0.0)),
                Waypoint(1.6, at["left"], at["right"], (0.0, 0.0)),
                # Come to rest around the handles before closing: a lagging controller that is
                # still descending would push the gripped tray into the table.
                Waypoint(0.6, at["left"], at["right"], (0.0, 0.0)),
            ]

        def lift(view: WorldView) -> list[Waypoint]:
            up = {}
            tray = view.object_pose("tray")
            for side in ("left", "right"):
                target = self.grasp_pose(tray, side)
                target[2, 3] += LIFT
                up[side] = target
            return [Waypoint(2.4, up["left"], up["right"], (1.0, 1.0)), Waypoint(0.8, None, None, (1.0, 1.0))]

        return [reach, hold_phase(1.0, (1.0, 1.0)), lift]
