"""The full 100 Hz whole-body control cycle, ROS-free: `WholeBodyController.step(now)`.

Per cycle (DESIGN.md, "The loop"):

1. wrench guard: every wrist reading is judged as it arrives (`set_wrench`), so a single sample
   over the limits latches it even when a 1 kHz sensor sends ten readings per cycle; the next
   cycle and every later one command zero velocity (only `reset_guard` releases it);
2. input checks: joint states, odometry and wrenches present, finite, not older than their
   timeouts and not stamped more than ``scheduler.future_tolerance_s`` ahead; no odometry jump
   (a pose change the base cannot drive, see ``InputConfig``) since the last accepted chunk; no
   refused chunk since the last accepted one; a chunk not older than the chunk timeout; joints
   within their limits (plus a tolerance). Anything else holds: zero velocity, mode ``holding``
   with the reason;
3. scheduler: the queued odom-frame targets interpolated at ``now`` (positions linearly,
   rotations on SO(3));
4. 1 Hz low-pass on the interpolated targets (restarted at the measured poses whenever tracking
   (re)starts, so leaving a hold never jumps);
5. admittance offset from the wrist wrenches;
6. whole-body differential IK QP (Pinocchio + daqp) → torso/arm rates and the base (v, ω) →
   wheel rates, each within its acceleration limit of the previous cycle's command (zero after a
   hold); the head pans/tilts toward the look-at point when the chunk carries one.

A chunk identical to the last accepted one (stamp, dt, channels and actions: a redelivery) is
ignored; a chunk stamped up to ``future_tolerance_s`` ahead of the newest odometry (a clock
offset) is anchored at the newest base pose. Before the first cycle the clock a chunk arrives
at may not have started (a node on sim time reads 0 until its first /clock, and the policy's
first chunk, planned on the simulator's clock, can come before it): a chunk then stamped ahead of
it by more than the tolerance is checked at once for its form and judged against the clock
(timing, anchoring) by the first cycle, not refused.

Clock rewinds (a simulator reset): the clock of the first input or cycle that shows it going back
starts the new episode at once (`note_clock`: histories cleared, `reset_time`), so a chunk of the
new episode that arrives before the next cycle is judged on the new clock, not refused as out of
order against the old one. Messages sent before the rewind and delivered after it (stamped on the
old clock, so "in the future") are leftovers: `from_before_rewind` tells them from genuinely
future-stamped ones (`mof_core.control.rewind`), and the caller drops them quietly.

Modes, by precedence: ``latched`` > ``holding`` > ``idle`` (no chunk received yet) > ``tracking``.
Every non-tracking cycle commands zero velocity with the grippers at their last command; before
the first chunk there is no gripper command to hold and the output says so (``command_valid``
false: send nothing).

`step` returns the same `ControlOutput` object every cycle (its arrays are overwritten: copy what
you keep), so the loop allocates little.
"""

from __future__ import annotations

import collections
import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Final, Literal

import numpy as np
import pinocchio as pin

from mof_core import robot_model
from mof_core.control.admittance import Admittance
from mof_core.control.chunk import ActionChunkData, ChunkRejected, DecodedChunk, decode_chunk
from mof_core.control.config import ControllerConfig
from mof_core.control.guard import WrenchGuard
from mof_core.control.head import HeadPointer
from mof_core.control.ik_qp import N_BASE, QP_JOINTS, IKResult, WholeBodyIK
from mof_core.control.latency import CommandHistory
from mof_core.control.lowpass import PoseLowPass, VectorLowPass
from mof_core.control.native_cycle import NativeTargetChain
from mof_core.control.odom_history import OdomHistory
from mof_core.control.rewind import RewindLeftovers
from mof_core.control.scheduler import VALUES, TargetQueue
from mof_core.rigid import all_finite, rotation_defect

#: what the controller is doing this cycle (`ControlOutput.mode`, /wbc/status mode)
ControllerMode = Literal["idle", "tracking", "holding", "latched"]
IDLE: Final = "idle"
TRACKING: Final = "tracking"
HOLDING: Final = "holding"
LATCHED: Final = "latched"
SIDES: tuple[str, str] = ("left", "right")
#: Joints whose measured positions the controller needs.
REQUIRED_JOINTS: tuple[str, ...] = robot_model.ACTUATED_JOINTS
N_COMMAND_VELOCITIES = len(robot_model.ACTUATED_JOINTS) + len(robot_model.WHEEL_JOINTS)


@dataclass
class ControllerStatusData:
    """Mirror of mof_msgs/ControllerStatus."""

    stamp: float = 0.0
    mode: ControllerMode = IDLE
    reason: str = ""
    guard_latched: bool = False
    guard_side: str = ""
    guard_wrench: np.ndarray = field(default_factory=lambda: np.zeros(6))
    left_position_error: float = 0.0
    right_position_error: float = 0.0
    left_orientation_error: float = 0.0
    right_orientation_error: float = 0.0
    qp_solve_time: float = 0.0
    chunk_age: float = -1.0


@dataclass
class ControlOutput:
    """A /wbc/joint_command in COMMAND_JOINTS order, and the status of the cycle.

    ``velocity`` (24,): ACTUATED_JOINTS then WHEEL_JOINTS (rad/s); ``position`` (24,): q + v·dt
    (informational); ``gripper`` (2,): left, right in [0, 1].
    """

    #: False until the first chunk gave a gripper command (and again after a clock jump back):
    #: the controller then has no gripper command to hold, and a zero command would open a hand
    #: a task starts closed on an object, so nothing should be sent (the robot's own command
    #: timeout keeps it still).
    command_valid: bool = False
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(N_COMMAND_VELOCITIES))
    position: np.ndarray = field(default_factory=lambda: np.zeros(N_COMMAND_VELOCITIES))
    gripper: np.ndarray = field(default_factory=lambda: np.zeros(2))
    status: ControllerStatusData = field(default_factory=ControllerStatusData)
    #: Commanded EE targets (after filter and admittance) in odom, (2, 3) and (2, 3, 3).
    target_positions: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))
    target_rotations: np.ndarray = field(default_factory=lambda: np.tile(np.eye(3), (2, 1, 1)))

    @property
    def names(self) -> tuple[str, ...]:
        return robot_model.COMMAND_JOINTS


class WholeBodyController:
    """Chunks and sensor readings in, joint velocities and a status out (see module docstring)."""

    def __init__(
        self, config: ControllerConfig | None = None, model: pin.Model | None = None, assembly: str = "auto"
    ) -> None:
        """``assembly``: how the IK's QP is built each cycle (`WholeBodyIK`: "auto", "c", "numpy")."""
        self.config = config = config or ControllerConfig()
        if model is None:
            model = robot_model.build_pinocchio_model(config.model_path or None)
        self.model = model
        dt = config.dt
        self.ik = WholeBodyIK(model, config.ik, dt, assembly)
        self.data = self.ik.data
        self.head = HeadPointer(model, config.head.gain)
        self.queue = TargetQueue(config.scheduler)
        self.odom = OdomHistory(config.inputs.odom_history_s, config.inputs.odom_lookup_tolerance_s)
        self.guard = WrenchGuard(config.guard)
        self.filters = [PoseLowPass(config.filter.cutoff_hz, dt) for _ in SIDES]
        self.look_filter = VectorLowPass(config.filter.cutoff_hz, dt, 3)
        self.admittance = [Admittance(config.admittance, dt) for _ in SIDES]
        self.wrench_filters = (
            [VectorLowPass(config.admittance.wrench_filter_hz, dt, 6) for _ in SIDES]
            if config.admittance.wrench_filter_hz > 0.0
            else None
        )
        # Joint-state bookkeeping.
        jids = [model.getJointId(n) for n in REQUIRED_JOINTS]
        self._required_idx_q = np.array([model.joints[j].idx_q for j in jids])
        self._q_min = model.lowerPositionLimit[self._required_idx_q]
        self._q_max = model.upperPositionLimit[self._required_idx_q]
        tol = config.inputs.joint_limit_tolerance_rad
        self._q_min_tol = self._q_min - tol
        self._q_max_tol = self._q_max + tol
        self._wheel_idx_q = np.array([model.joints[model.getJointId(n)].idx_q for n in robot_model.WHEEL_JOINTS])
        self._names_cache: tuple[str, ...] | None = None
        self._name_index = np.zeros(len(REQUIRED_JOINTS), dtype=int)
        self._wheel_index: np.ndarray | None = None
        self.q = pin.neutral(model)
        self._joint_positions = np.zeros(len(REQUIRED_JOINTS))
        self._wheel_positions = np.zeros(len(robot_model.WHEEL_JOINTS))
        self._joint_stamp = -math.inf
        self._joint_fault = "no joint states received yet"
        self._odom_stamp = -math.inf
        self._odom_fault = "no odometry received yet"
        self._odom_position = np.zeros(3)
        self._odom_quat = np.array([0.0, 0.0, 0.0, 1.0])  # x, y, z, w (Pinocchio order)
        self._wrench = np.zeros((2, 6))
        self._wrench_stamp = np.full(2, -math.inf)
        self._wrench_fault = ["no wrench received yet", "no wrench received yet"]
        self._chunk_fault = ""
        #: A chunk stamped after the newest odometry, waiting for odometry at its stamp.
        self._pending: DecodedChunk | None = None
        # Odometry jump: the reason (held until a chunk stamped at or after the jump arrives).
        self._odom_jump = ""
        self._odom_jump_stamp = -math.inf
        #: Odometry readings that arrived older than the newest (see `set_odom`), newest last.
        self._odom_early: collections.deque[tuple[float, np.ndarray]] = collections.deque(maxlen=64)
        self._last_chunk: ActionChunkData | None = None  # a chunk equal to it is a redelivery
        #: Chunks ignored as exact duplicates of the last accepted one.
        self.duplicate_chunks = 0
        #: The previous cycle's QP command u (zeros after a hold), for the acceleration limits.
        self._previous_u = np.zeros(N_BASE + len(QP_JOINTS))
        self._any_chunk = False
        self._gripper = np.zeros(2)
        self._gripper_known = False
        self._mode = IDLE
        self._reason = ""
        self._last_now = -math.inf
        #: A chunk that arrived before the first cycle, to be judged by it (module doc).
        self._unjudged: ActionChunkData | None = None
        #: The status reason of the first cycle after a rewind an input noticed ("": none).
        self._rewind_reason = ""
        #: Messages from before a clock rewind (`from_before_rewind`), counted by source.
        self.leftovers = RewindLeftovers(config.scheduler.future_tolerance_s)
        # Per-cycle buffers.
        self.output = ControlOutput()
        # Views into one row the scheduler fills with a single multiply-add.
        self._values = np.zeros(VALUES)
        self._positions = self._values[:6].reshape(2, 3)
        self._grippers = self._values[6:8]
        self._look = self._values[8:11]
        self._rotations = np.tile(np.eye(3), (2, 1, 1))
        # Command index map: QP variables → command order.
        command = list(robot_model.ACTUATED_JOINTS)
        self._cmd_qp = np.array([command.index(n) for n in QP_JOINTS])
        self._cmd_head = np.array([command.index(n) for n in robot_model.HEAD_JOINTS])
        self._cmd_qp_idx_q = self.ik.idx_q
        self._head_idx_q = self.head.idx_q
        self._cmd_actuated_idx_q = self._required_idx_q
        self.last_ik: IKResult | None = None
        self._wheel_matrix = self.ik.drive.wheel_matrix
        inputs = config.inputs
        #: The commands the readings do not show yet (None: readings used as they are).
        self.history = (
            CommandHistory(len(REQUIRED_JOINTS), dt, max(inputs.joint_state_timeout_s, inputs.odom_timeout_s),
                           inputs.command_latency_s)
            if inputs.latency_compensation
            else None
        )  # fmt: skip
        # (v, ω) of the axle → the base origin's body velocity (v_x, v_y, ω): rows x, y, yaw of B.
        self._base_twist_rows = np.asarray(self.ik.drive.twist_matrix)[[0, 1, 5]]
        #: The joints at the cycle's time: measured, carried forward by the history.
        self._joints_now = np.zeros(len(REQUIRED_JOINTS))
        #: The target chain in C where the QP is (`native_cycle`), else None: `_targets_numpy`.
        self._native_targets = (
            NativeTargetChain(self.filters, self.wrench_filters, self.admittance, self.data, self.ik.ee_frames,
                              self._positions, self._rotations, self._wrench, self.output.target_positions,
                              self.output.target_rotations)
            if self.ik.assembly == "c"
            else None
        )  # fmt: skip

    # ------------------------------------------------------------------------------ inputs
    @property
    def mode(self) -> str:
        return self._mode

    def set_joint_state(
        self, stamp: float, names: Sequence[str], positions: Sequence[float] | np.ndarray
    ) -> None:
        """A /joint_states reading (all joints by name); a bad one holds the robot until a good one."""
        names_t = tuple(names)
        if names_t != self._names_cache:
            lookup = {n: i for i, n in enumerate(names_t)}
            missing = [n for n in REQUIRED_JOINTS if n not in lookup]
            if missing:
                self._joint_fault = f"joint states lack {missing}"
                self._names_cache = None
                return
            if len(lookup) != len(names_t):
                self._joint_fault = "joint states name a joint twice"
                self._names_cache = None
                return
            self._name_index = np.array([lookup[n] for n in REQUIRED_JOINTS])
            wheels = [lookup.get(n) for n in robot_model.WHEEL_JOINTS]
            self._wheel_index = None if any(w is None for w in wheels) else np.array(wheels)
            self._names_cache = names_t
        pos = np.asarray(positions, dtype=float)
        if pos.shape != (len(names_t),):
            self._joint_fault = f"joint states have {pos.size} positions for {len(names_t)} names"
            return
        if not math.isfinite(stamp):
            self._joint_fault = "joint state stamp is not finite"
            return
        values = pos[self._name_index]
        if not all_finite(values):
            bad = [REQUIRED_JOINTS[i] for i in np.flatnonzero(~np.isfinite(values))]
            self._joint_fault = f"joint states not finite for {bad}"
            return
        # Checked here, once per reading, rather than in every cycle.
        if (values < self._q_min_tol).any() or (values > self._q_max_tol).any():
            outside = (values < self._q_min_tol) | (values > self._q_max_tol)
            bad = [REQUIRED_JOINTS[i] for i in np.flatnonzero(outside)]
            tol = self.config.inputs.joint_limit_tolerance_rad
            self._joint_fault = f"joints outside their limits by more than {tol:g} rad: {bad}"
            return
        self._joint_positions[:] = values
        if self._wheel_index is not None:
            wheel = pos[self._wheel_index]
            if np.all(np.isfinite(wheel)):
                self._wheel_positions[:] = wheel
        self._joint_stamp = float(stamp)
        self._joint_fault = ""

    def set_odom(self, stamp: float, pose: np.ndarray) -> None:
        """An /odom reading: the 4×4 pose of the base in odom. Out-of-order readings are ignored
        (the newer pose stays; the age check catches a stalled stream)."""
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (4, 4) or not math.isfinite(stamp):
            self._odom_fault = "odometry has the wrong shape or a non-finite stamp"
            return
        if not all_finite(pose):
            self._odom_fault = "odometry is not finite"
            return
        R = pose[:3, :3]
        orth, det = rotation_defect(R)
        if orth > 1e-6 or det < 0.0:
            self._odom_fault = "odometry rotation is not a rotation matrix"
            return
        if stamp <= self._odom_stamp:
            tolerance = self.config.scheduler.future_tolerance_s
            if self._odom_stamp > self._last_now + tolerance >= stamp:
                # The history is ahead of the clock and this reading is not: the newest ones were
                # the old episode's, delivered after the rewind had been noticed. Start over from
                # this one (kept, the present readings would all be dropped as out of order).
                self.odom.clear()
                self._odom_stamp = -math.inf
            else:
                # out of order, or the first readings of a new episode after the clock jumped
                # back that came before the cycle noticing the jump: kept to be replayed
                # (`reset_time`)
                self._odom_early.append((float(stamp), pose.copy()))
                return
        if len(self.odom):
            self._check_odom_jump(float(stamp), pose)
        self.odom.append(float(stamp), pose)
        self._odom_position[:] = pose[:3, 3]
        self._odom_quat[:] = pin.Quaternion(R).coeffs()  # x, y, z, w
        self._odom_stamp = float(stamp)
        self._odom_fault = ""

    def _check_odom_jump(self, stamp: float, pose: np.ndarray) -> None:
        """Compare a reading with the previous one: ‖Δp‖ ≤ v_max·Δt + m, angle(R₀ᵀR) ≤ ω_max·Δt + m_r
        (Δt capped at the odometry timeout). Beyond it the odometry frame moved: drop every target
        anchored in the old one (the queue and the history) and hold until a chunk stamped at or
        after ``stamp`` arrives. The base cannot drive faster than its wheels, whatever it was
        commanded, so the bound needs no model of the command."""
        inputs = self.config.inputs
        previous = self.odom.latest_pose()
        dt = min(stamp - self._odom_stamp, inputs.odom_timeout_s)
        # on Python floats: NumPy's dispatch would cost more than these 12 products (every reading)
        a, b = previous.tolist(), pose.tolist()
        dp = math.sqrt((b[0][3] - a[0][3]) ** 2 + (b[1][3] - a[1][3]) ** 2 + (b[2][3] - a[2][3]) ** 2)
        trace = sum(map(operator.mul, a[0][:3] + a[1][:3] + a[2][:3], b[0][:3] + b[1][:3] + b[2][:3]))  # tr(R₀ᵀR)
        cos = 0.5 * (trace - 1.0)
        angle = math.acos(max(-1.0, min(1.0, cos)))
        bound_p = inputs.odom_max_speed_m_s * dt + inputs.odom_jump_margin_m
        bound_r = inputs.odom_max_yaw_rate_rad_s * dt + inputs.odom_jump_margin_rad
        if dp <= bound_p and angle <= bound_r:
            return
        self._odom_jump = (
            f"odometry jumped {dp:.3f} m / {math.degrees(angle):.1f}° in {stamp - self._odom_stamp:.3f} s "
            f"(bound {bound_p:.3f} m / {math.degrees(bound_r):.1f}° from inputs.odom_max_speed_m_s, "
            "odom_max_yaw_rate_rad_s and the margins): targets anchored in the old odometry dropped, "
            "waiting for a chunk stamped after the jump"
        )
        self._odom_jump_stamp = stamp
        self.odom.clear()
        self.queue.clear()

    def input_fault(self, source: str, reason: str) -> None:
        """A message that could not even be read (the node's converter refused it): hold.

        ``source`` is one of ``chunk``, ``joint_states``, ``odom``, ``left_wrench``,
        ``right_wrench``; the fault clears with the next good message of that source.
        """
        if source == "chunk":
            self._chunk_fault = f"chunk refused: {reason}"
        elif source == "joint_states":
            self._joint_fault = f"joint states refused: {reason}"
        elif source == "odom":
            self._odom_fault = f"odometry refused: {reason}"
        elif source in ("left_wrench", "right_wrench"):
            side = source.split("_")[0]
            self._wrench_fault[SIDES.index(side)] = f"{side} wrench refused: {reason}"
        else:
            raise ValueError(f"unknown input source {source!r}")

    def set_wrench(
        self, side: str, stamp: float, force: Sequence[float] | np.ndarray, torque: Sequence[float] | np.ndarray
    ) -> None:
        """A /{side}_ee/wrench reading: external wrench on the hand, tool frame."""
        k = SIDES.index(side)
        f = np.asarray(force, dtype=float)
        t = np.asarray(torque, dtype=float)
        if f.shape != (3,) or t.shape != (3,) or not math.isfinite(stamp):
            self._wrench_fault[k] = f"{side} wrench has the wrong shape or a non-finite stamp"
            return
        if not (all_finite(f) and all_finite(t)):
            self._wrench_fault[k] = f"{side} wrench is not finite"
            return
        self._wrench[k, :3] = f
        self._wrench[k, 3:] = t
        self._wrench_stamp[k] = float(stamp)
        self._wrench_fault[k] = ""
        # Judged here, on every sample: the cycle sees only the newest one.
        self.guard.check(side, self._wrench[k, :3], self._wrench[k, 3:])

    def submit_chunk(self, chunk: ActionChunkData, now: float) -> str:
        """Queue a chunk; returns "" when accepted, else the reason it was refused.

        A refused chunk holds the robot until a valid chunk arrives. An exact duplicate of the last
        accepted chunk (a redelivery) is ignored and returns "".
        """
        self.note_clock(now)
        if self._is_duplicate(chunk):
            self.duplicate_chunks += 1
            return ""
        try:
            decoded = decode_chunk(chunk, self.config.scheduler)
            if self._last_now == -math.inf and decoded.stamp - now > self.config.scheduler.future_tolerance_s:
                # ahead of a clock that may not have started (no cycle yet): the first cycle judges it
                self._unjudged = chunk
                return ""
            self.queue.check_timing(decoded.stamp, decoded.times, now)
            if decoded.stamp < self._odom_jump_stamp:
                raise ChunkRejected(
                    f"chunk stamped {decoded.stamp:.3f}, before the odometry jump at {self._odom_jump_stamp:.3f}: "
                    "its base frame is in the old odometry"
                )
            if self._odometry_behind(decoded.stamp, now):
                # The odometry of the chunk's stamp is still on its way (the odometry stream lags
                # the policy's): keep tracking the current chunk and anchor this one once it is
                # in (`_anchor_pending`), instead of refusing it and holding for a replan period.
                self._pending = decoded
            else:
                self._pending = None
                self._queue_anchored(decoded, now)
        except ChunkRejected as exc:
            self._chunk_fault = f"chunk refused: {exc}"
            return str(exc)
        self._chunk_fault = ""
        self._odom_jump = ""
        self._any_chunk = True
        self._last_chunk = chunk
        return ""

    def _is_duplicate(self, chunk: ActionChunkData) -> bool:
        return self._last_chunk is not None and chunk == self._last_chunk  # every field, actions bitwise

    def _odometry_behind(self, stamp: float, now: float) -> bool:
        """Whether odometry at ``stamp`` has not arrived yet: none at all (a policy that starts
        planning before the controller's first odometry reading: refusing its chunk would hold
        the robot for a whole replan period), or, for a stamp not ahead of the controller's clock
        ``now``, the newest reading older than the stamp by more than the lookup tolerance (a
        stamp ahead of the clock is a clock offset: `_anchor_pose`)."""
        if len(self.odom) == 0:
            return True
        return stamp <= now and stamp - self.odom.latest_time > self.config.inputs.odom_lookup_tolerance_s

    def _queue_anchored(self, decoded: DecodedChunk, now: float) -> None:
        """Anchor a decoded chunk in odom at its stamp and queue it (raises ChunkRejected)."""
        base = self._anchor_pose(decoded.stamp, now)
        R, t = base[:3, :3], base[:3, 3]
        # ᵒT_target = ᵒT_b(stamp) · ᵇT_target
        positions = decoded.positions @ R.T + t
        rotations = R @ decoded.rotations  # broadcast over (step, arm)
        look = None if decoded.look_at is None else decoded.look_at @ R.T + t
        anchored = type(decoded)(decoded.stamp, decoded.times, positions, rotations, decoded.grippers, look)
        self.queue.submit(anchored, now)

    def _anchor_pending(self, now: float) -> None:
        """Queue the pending chunk once odometry at its stamp is in. Waiting is safe: the pending
        chunk commands nothing until it is anchored, the current chunk goes on (and a stale
        odometry stream holds the robot by itself). It is refused (hold) when its odometry has
        not come within the chunk timeout, after which it would be refused as too old anyway."""
        pending = self._pending
        if pending is None:
            return
        if self._odometry_behind(pending.stamp, now):
            late = now - pending.stamp
            timeout = self.config.scheduler.chunk_timeout_s
            if late > timeout:
                self._pending = None
                self._chunk_fault = (
                    f"chunk refused: no odometry at its stamp {pending.stamp:.3f} within {late:.3f} s "
                    f"(scheduler.chunk_timeout_s {timeout:g})"
                )
            return
        self._pending = None
        try:
            self._queue_anchored(pending, now)
        except ChunkRejected as exc:
            self._chunk_fault = f"chunk refused: {exc}"

    def _anchor_pose(self, stamp: float, now: float) -> np.ndarray:
        """ᵒT_b at a chunk's stamp. A stamp ahead of the newest (fresh) odometry, up to the future
        tolerance `check_timing` already enforced, is a clock offset: the newest pose is the best
        estimate of the base at that stamp."""
        try:
            latest = self.odom.latest_time
            if stamp > latest and now - latest <= self.config.inputs.odom_timeout_s:
                return self.odom.latest_pose().copy()
            if self._at_rest_before_history(stamp):
                return self.odom.earliest_pose().copy()
            return self.odom.lookup(stamp)
        except LookupError as exc:
            raise ChunkRejected(f"cannot anchor the chunk in odom: {exc}") from exc

    def _at_rest_before_history(self, stamp: float) -> bool:
        """Whether a stamp before the odometry history may take its earliest pose: nothing has
        been anchored since the start or the last rewind (the controller has commanded no motion,
        the robot's command timeout keeps it still) and every stored reading lies within
        ``inputs.odom_at_rest_*`` of the earliest, so the base stood still from the stamp on.
        This is the chunk the policy planned on readings the controller never got (it joined the
        stream late, or lost readings in a stall right after a reset: "no odometry at t=0.550:
        the history starts at 1.760" in `mof sim`, a replan period held)."""
        inputs = self.config.inputs
        if math.isfinite(self.queue.newest_stamp) or stamp >= self.odom.earliest_time - inputs.odom_lookup_tolerance_s:
            return False
        distance, angle = self.odom.deviation_from_earliest()
        return distance <= inputs.odom_at_rest_position_m and angle <= inputs.odom_at_rest_angle_rad

    def reset_guard(self) -> None:
        """/wbc/reset_guard: release the latched wrench guard."""
        self.guard.reset()

    # ------------------------------------------------------------------------------ clock rewinds
    def note_clock(self, now: float) -> bool:
        """The clock ``now`` at an input's arrival (or a cycle). Earlier than the last cycle's, it
        went back (a simulator reset): the histories are cleared at once (`reset_time`), the next
        cycle holds idle with the reason, and `from_before_rewind` can tell the old clock's
        leftovers. True when it went back."""
        if not now < self._last_now:
            return False
        before = self._last_now
        self.reset_time(now)
        self._last_now = now
        self.leftovers.rewound(before, now)
        self._rewind_reason = f"clock jumped back to {now:.3f} s: chunk and odometry histories cleared"
        return True

    def from_before_rewind(self, source: str, stamp: float, now: float) -> bool:
        """Whether a message of ``source`` (as in `input_fault`) stamped ``stamp`` and received at
        ``now`` was sent before a clock rewind and is to be dropped (counted in
        ``leftovers.dropped``): ahead of the new clock by more than the future tolerance, right
        after the rewind, before its source sent anything on the new clock, and not beyond the
        old clock (`mof_core.control.rewind`). A message stamped ahead of the clock outside that
        is refused by the usual rules. Notes the clock first (`note_clock`)."""
        self.note_clock(now)
        return self.leftovers.is_leftover(source, stamp, now)

    # ------------------------------------------------------------------------------ cycle
    def _stamp_fault(self, what: str, stamp: float, now: float, timeout: float, timeout_name: str) -> str:
        """"" when ``stamp`` is fresh: at most ``timeout`` old, at most future_tolerance_s ahead
        (one tolerance for every input's clock offset, chunks included)."""
        age = now - stamp
        if age > timeout:
            return f"{what} {age:.3f} s old (inputs.{timeout_name} {timeout:g})"
        future = self.config.scheduler.future_tolerance_s
        if -age > future:
            return f"{what} stamped {-age:.3f} s in the future (scheduler.future_tolerance_s {future:g})"
        return ""

    def _input_fault(self, now: float) -> str:
        inputs = self.config.inputs
        if self._joint_fault:
            return self._joint_fault
        fault = self._stamp_fault("joint states are", self._joint_stamp, now, inputs.joint_state_timeout_s, "joint_state_timeout_s")
        if fault:
            return fault
        if self._odom_fault:
            return self._odom_fault
        fault = self._stamp_fault("odometry is", self._odom_stamp, now, inputs.odom_timeout_s, "odom_timeout_s")
        if fault:
            return fault
        if inputs.require_wrench:
            for k in range(2):
                if self._wrench_fault[k]:
                    return self._wrench_fault[k]
                fault = self._stamp_fault(
                    f"{SIDES[k]} wrench is", float(self._wrench_stamp[k]), now, inputs.wrench_timeout_s, "wrench_timeout_s"
                )
                if fault:
                    return fault
        return ""

    def _hold(self, now: float, mode: ControllerMode, reason: str) -> ControlOutput:
        out = self.output
        out.velocity[:] = 0.0
        self._previous_u[:] = 0.0
        out.position[: len(REQUIRED_JOINTS)] = self._joint_positions
        out.position[len(REQUIRED_JOINTS) :] = self._wheel_positions
        out.gripper[:] = self._gripper
        out.command_valid = self._gripper_known
        status = out.status
        status.mode = mode
        status.reason = reason
        status.qp_solve_time = 0.0
        self._finish_status(now)
        self._mode = mode
        self._reason = reason
        return out

    def fail_safe(self, now: float, reason: str) -> ControlOutput:
        """The hold command for a cycle that could not run (the caller caught an error)."""
        return self._hold(now, HOLDING, reason)

    def _finish_status(self, now: float) -> None:
        status = self.output.status
        status.stamp = now
        status.guard_latched = self.guard.latched
        status.guard_side = self.guard.side
        status.guard_wrench[:] = self.guard.wrench
        status.chunk_age = now - self.queue.newest_stamp if self._any_chunk else -1.0

    def reset_time(self, now: float | None = None) -> None:
        """Forget every time-stamped history (chunks, odometry, sensor stamps): the clock jumped
        back to ``now`` (a simulator reset). The guard keeps its state: only /wbc/reset_guard
        releases it.

        Odometry of the new episode that arrived before this cycle noticed the jump was refused
        as out of order then; the readings stamped up to ``now`` are put into the new history,
        so a chunk the policy planned on them right after the reset can be anchored (without
        them it was refused, "no odometry at t=0.534: the history starts at 0.594", and the
        robot held for a whole replan period at the start of every episode of `mof sim`)."""
        self.queue = TargetQueue(self.config.scheduler)
        self.odom.clear()
        self._odom_stamp = -math.inf
        early = sorted(self._odom_early, key=lambda reading: reading[0])
        self._odom_early.clear()
        self._joint_stamp = -math.inf
        self._wrench_stamp[:] = -math.inf
        self._chunk_fault = ""
        self._pending = None
        self._unjudged = None
        self._odom_jump = ""
        self._odom_jump_stamp = -math.inf
        self._last_chunk = None
        self._any_chunk = False
        self._gripper_known = False
        self._mode = IDLE
        if self.history is not None:
            self.history.clear()
        if now is not None:
            for stamp, pose in early:
                if stamp <= now:
                    self.set_odom(stamp, pose)

    def _targets_numpy(self, out: ControlOutput) -> None:
        """Per arm: the 1 Hz filter of the sampled target, the wrench filter, the admittance and
        the commanded pose into ``out`` (`native_cycle.NativeTargetChain` is the same in C)."""
        ik = self.ik
        for k in range(2):
            filt = self.filters[k]
            filt.update(self._positions[k], self._rotations[k])
            R_ee = ik.ee_pose(k).rotation
            wrench = self._wrench[k]
            if self.wrench_filters is not None:
                self.wrench_filters[k].update(wrench)
                wrench = self.wrench_filters[k].value
            self.admittance[k].update(wrench[:3], wrench[3:], R_ee, filt.rotation)
            self.admittance[k].apply(filt.position, filt.rotation, out.target_positions[k], out.target_rotations[k])

    def step(self, now: float) -> ControlOutput:
        """One control cycle at time ``now`` (s, the clock the stamps use)."""
        cfg = self.config
        self.note_clock(now)
        first = self._last_now == -math.inf
        self._last_now = now
        if self._rewind_reason:
            reason, self._rewind_reason = self._rewind_reason, ""
            return self._hold(now, IDLE, reason)
        if first and self._unjudged is not None:  # a chunk that came before this first cycle
            chunk, self._unjudged = self._unjudged, None
            self.submit_chunk(chunk, now)
        self._anchor_pending(now)
        # 1. Guard: every reading was judged on arrival (set_wrench).
        if self.guard.latched:
            return self._hold(now, LATCHED, self.guard.reason())
        # 2. Inputs.
        fault = self._input_fault(now)
        if fault:
            return self._hold(now, HOLDING, fault)
        if self._odom_jump:
            return self._hold(now, HOLDING, self._odom_jump)
        if self._chunk_fault:
            return self._hold(now, HOLDING, self._chunk_fault)
        if not self._any_chunk:
            return self._hold(now, IDLE, "no action chunk received yet")
        age = now - self.queue.newest_stamp
        if age > cfg.scheduler.chunk_timeout_s:
            return self._hold(
                now, HOLDING, f"no chunk newer than {cfg.scheduler.chunk_timeout_s:g} s (newest is {age:.3f} s old)"
            )
        q = self.q
        q[:3] = self._odom_position
        q[3:7] = self._odom_quat
        joints = self._joints_now
        joints[:] = self._joint_positions
        history = self.history
        if history is not None and history.pending(self._joint_stamp, now):
            joints += history.joint_motion(self._joint_stamp, now)
        if history is not None and history.pending(self._odom_stamp, now):
            # (Without a pending command, lockstep, both corrections are zero: skipped.)
            qx, qy, qz, qw = self._odom_quat
            yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            dp, dyaw = history.base_motion(self._odom_stamp, now, yaw)
            if dyaw != 0.0 or dp.any():
                q[:2] += dp
                turn = pin.Quaternion(math.cos(0.5 * dyaw), 0.0, 0.0, math.sin(0.5 * dyaw))  # w, x, y, z
                q[3:7] = (turn * pin.Quaternion(self._odom_quat)).coeffs()  # a yaw about odom's z
        q[self._required_idx_q] = joints
        # 3.-5. Targets.
        ik = self.ik
        ik.forward(q)
        restart = self._mode != TRACKING
        if restart:
            for k in range(2):
                pose = ik.ee_pose(k)
                self.filters[k].reset(pose.translation, pose.rotation)
                self.admittance[k].reset()
                if self.wrench_filters is not None:
                    self.wrench_filters[k].reset(self._wrench[k])
            self.look_filter.initialized = False
        # (past actions are dropped when a chunk is submitted, in its callback: the cycle only
        # reads the queue, whose segment search walks on from the last cycle's)
        out = self.output
        chain = self._native_targets
        if chain is not None and chain.ready():
            # the sample and `_targets_numpy`, in C (the filters were reset above if they had no state)
            chain.run_sampled(self.queue, now, self._values)
        else:
            self.queue.sample(now, self._values, self._rotations)
            self._targets_numpy(out)
        # 6. IK, with the commanded targets' motion over the last cycle fed forward.
        if restart:
            self._previous_u[:] = 0.0  # the hold before commanded zero
        result = ik.solve(q, out.target_positions, out.target_rotations, cfg.ik.feedforward, restart, self._previous_u)
        self.last_ik = result
        if not result.ok:
            return self._hold(now, HOLDING, result.reason)
        self._previous_u[:] = result.velocity
        velocity = out.velocity
        velocity[:] = 0.0
        velocity[self._cmd_qp] = result.velocity[N_BASE:]
        if cfg.head.look_at_enabled and self.queue.has_look_at and np.all(np.isfinite(self._look)):
            self.look_filter.update(self._look)
            velocity[self._cmd_head] = self.head.velocity(self.data, q, self.look_filter.value)
        n_act = len(REQUIRED_JOINTS)
        np.matmul(self._wheel_matrix, result.velocity[:N_BASE], out=velocity[n_act:])
        dt = cfg.dt
        np.multiply(velocity[:n_act], dt, out=out.position[:n_act])
        out.position[:n_act] += joints
        if self.history is not None:
            self.history.append(now, velocity[:n_act], self._base_twist_rows @ result.velocity[:N_BASE])
        out.position[n_act:] = self._wheel_positions + dt * velocity[n_act:]
        self._gripper[:] = self._grippers
        self._gripper_known = True
        out.gripper[:] = self._gripper
        out.command_valid = True
        status = out.status
        status.mode = TRACKING
        status.reason = ""
        status.left_position_error = float(result.position_errors[0])
        status.right_position_error = float(result.position_errors[1])
        status.left_orientation_error = float(result.orientation_errors[0])
        status.right_orientation_error = float(result.orientation_errors[1])
        status.qp_solve_time = result.solve_time_s
        self._finish_status(now)
        self._mode = TRACKING
        self._reason = ""
        return out
