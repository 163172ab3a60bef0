"""Whole-body differential IK as one dense QP, assembled with numpy and solved by daqp (item 4).

Decision variable: the displacement over one control period, x = dt·u ∈ ℝ²², u = [v, ω (the
differential-drive base, see `base_drive`), torso (6), right arm (7), left arm (7)]. In the
robot's tangent space (Pinocchio, nv = 34) it is Δq = S x with S the selection that puts B[v, ω]
on the free-flyer columns and the joint displacements on theirs.

Objective, in pin-pink's convention (a task with cost vector w contributes ½‖W (J Δq − α e)‖²,
W = diag(w), so the objective is a weighted least-squares problem with weights w²):

* each end effector (FrameTask): e = log₆(T_ee⁻¹ T_target) (body twist to the target),
  J = Jlog₆(T_target⁻¹ T_ee) · ᵇJ_ee S, cost (10⁴ · 1₃, 10⁴ · 1₃), gain α = ``ee_gain``;
* torso posture toward the nominal torso joints (PostureTask), cost 200, gain ``posture_gain``;
  arm posture likewise with cost 0 (disabled, as in the paper);
* joint-velocity regularization (pink's DampingTask): ½‖10 Δq_joints‖²;
* the base (a FrameTask on the base held at its current pose): ½‖diag(5000·dt·1₆) B [Δv, Δω]‖²
  (see "Units of the base weight" below);
* Tikhonov damping ½·10⁻⁶‖x‖² (pink's ``damping``).

Constraints (x = 0 satisfies all of them while the robot is inside its limits, so the problem
stays feasible):

* joint position limits as pink's ConfigurationLimit: g (q_min − q) ≤ Δq ≤ g (q_max − q), g = 0.5;
* joint velocity limits: |Δq| ≤ v_max dt;
* wheel rate limits through the drive: |A [Δv, Δω]| ≤ θ̇_max dt (A from `base_drive`);
* the torso–base displacement: the torso frame's origin in the base frame, p = R_bᵀ (p_torso −
  p_base), may move at most (0.15, 0.15) m in x and y from where it is at the nominal torso
  posture, p*: |pₓ,ᵧ − p*ₓ,ᵧ + (R_bᵀ J_torso Δq)ₓ,ᵧ| ≤ (0.15, 0.15) m (linearized); when p has
  crept outside (the linearization error of a cycle), it asks to come back by up to 2 mm per
  cycle, and if that is infeasible only forbids moving further out. (Relative to the nominal posture
  because the RB-Y1's home torso already leans 0.17 m ahead of the base origin.)
* accelerations, when the caller passes the previous command u₀ (the controller does; a bare
  solve does not): |x − dt·u₀| ≤ a_max dt² per variable (``ik.*_acceleration_limit``), i.e.
  |u − u₀| ≤ a_max dt. The window is clipped into the position/velocity box above, so the box
  stays non-empty and the safety limits win where the two disagree; should the general rows
  (torso, wheels) make it infeasible, the solve is repeated with the box alone.

Units of the base weight. The paper's controller (App. D.3) tracks the hands with weights 10⁴,
"smooths the solution in velocity space" with joint weight 10, and "regularizes the mobile base
more strongly" with 5000, its penalty on the base's deviation from its current pose over the
control period. In a QP over velocities u those terms read ‖10⁴(J u − α e/dt)‖², ‖10 u_j‖² (both
per second) and ‖5000 · dt·B u‖² (the base's displacement in one cycle, metres and radians).
Multiplying the objective by dt² (same minimizer) gives our displacement form: the velocity-space
terms keep their numbers and the base's becomes 5000·dt = 50 at 100 Hz. Weighing the base's
displacement with 5000 directly, as a pink FrameTask on x would, weighs base travel 100×
(10⁴× in the objective) more, relative to the joints, than the paper meant: in a kinematic test the hands'
target moved 0.35 m ahead and the base covered 0.001 m of it (the torso leaned 0.13 m
instead); with 5000·dt the base covers 0.27 m and the torso stays within 6 mm of its
nominal offset (docs/controller.md). The YAML keeps the paper's 5000.

This reproduces pink's objective exactly on the 22-D subspace (a test compares H and c with
``pink.build_ik`` on the same tasks, the base FrameTask with cost 5000·dt); pink itself is not used in the loop because its generic
assembly over the 34-D tangent space measured p99 up to 1.6 ms here, over the 0.5 ms budget.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import daqp
import numpy as np
import pinocchio as pin

from mof_core import robot_model
from mof_core.control.base_drive import DifferentialDrive
from mof_core.control.config import IKConfig
from mof_core.control.native_cycle import NativeQPAssembly

#: The joints the QP commands, after the two base variables (v, ω).
QP_JOINTS: tuple[str, ...] = robot_model.TORSO_JOINTS + robot_model.RIGHT_ARM_JOINTS + robot_model.LEFT_ARM_JOINTS
N_BASE = 2
N_VARS = N_BASE + len(QP_JOINTS)
#: `WholeBodyIK.solve`'s verdicts on daqp's solution (the C assembly's `finish` returns the same).
USABLE, NON_FINITE, OUTSIDE_BOUNDS = 0, 1, 2
#: `WholeBodyIK`'s ``assembly`` choices.
ASSEMBLIES = ("auto", "c", "numpy")
#: Largest step (m per cycle) back into the torso–base box the QP asks for when outside it.
TORSO_RECOVERY_M = 0.002
#: End-effector frames in arm order (0 = left, 1 = right).
EE_FRAME_NAMES: tuple[str, str] = (robot_model.EE_FRAMES["left"].name, robot_model.EE_FRAMES["right"].name)
_EXIT_FLAGS = {
    -1: "infeasible",
    -2: "cycling detected",
    -3: "unbounded",
    -4: "iteration limit reached",
    -5: "non-convex problem",
    -6: "overdetermined initial active set",
    -7: "time limit reached",
}


@dataclass(slots=True)
class IKResult:
    """One solve: velocities u (N_VARS,), and whether the QP gave a usable solution."""

    ok: bool
    velocity: np.ndarray
    reason: str = ""
    exitflag: int = 0
    solve_time_s: float = 0.0
    iterations: int = 0
    position_errors: np.ndarray = field(default_factory=lambda: np.zeros(2))
    orientation_errors: np.ndarray = field(default_factory=lambda: np.zeros(2))


class WholeBodyIK:
    """Differential IK on a Pinocchio model of the RB-Y1 (free joint ``root_joint``)."""

    def __init__(self, model: pin.Model, config: IKConfig, dt: float, assembly: str = "auto") -> None:
        """``assembly``: who builds the QP each cycle: "c" (`native_cycle.NativeQPAssembly`,
        RuntimeError where it cannot be built), "numpy" (the reference), or "auto" (C where it
        builds, else numpy; `assembly` and `assembly_note` say which and why)."""
        if assembly not in ASSEMBLIES:
            raise ValueError(f"assembly must be one of {ASSEMBLIES}, got {assembly!r}")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        if model.names[1] != robot_model.ROOT_JOINT:
            raise ValueError(f"the model's free joint must be named {robot_model.ROOT_JOINT!r}, got {model.names[1]!r}")
        self.model = model
        self.data = model.createData()
        self.config = config
        self.dt = float(dt)
        self.drive = DifferentialDrive.from_model(model)
        self.B = self.drive.twist_matrix
        for name in (*EE_FRAME_NAMES, config.torso_frame, "base"):
            if not model.existFrame(name):
                raise ValueError(f"frame {name!r} is not in the model")
        self.ee_frames = tuple(model.getFrameId(n) for n in EE_FRAME_NAMES)
        self.torso_frame = model.getFrameId(config.torso_frame)
        self.base_frame = model.getFrameId("base")
        jids = [model.getJointId(n) for n in QP_JOINTS]
        self.idx_q = np.array([model.joints[j].idx_q for j in jids])
        self.idx_v = np.array([model.joints[j].idx_v for j in jids])
        self.q_min = model.lowerPositionLimit[self.idx_q].copy()
        self.q_max = model.upperPositionLimit[self.idx_q].copy()
        scale = config.velocity_limit_scale
        self.v_max = scale * np.array([robot_model.JOINT_VELOCITY_LIMITS[n] for n in QP_JOINTS])
        self.wheel_v_max = scale * np.array([robot_model.JOINT_VELOCITY_LIMITS[n] for n in robot_model.WHEEL_JOINTS])
        nj = len(QP_JOINTS)
        torso = slice(N_BASE, N_BASE + 6)
        arms = slice(N_BASE + 6, N_VARS)
        self._torso = torso
        self._arms = arms
        self.q_nominal = np.concatenate([config.torso_nominal, config.arm_nominal])
        # Constant part of the Hessian: damping, joint regularization, postures, base task.
        posture_w2 = np.zeros(nj)
        posture_w2[:6] = config.torso_posture_weight**2
        posture_w2[6:] = config.arm_posture_weight**2
        self._posture_w2 = posture_w2
        # The base weights penalize the base's displacement over one cycle in a velocity-space
        # objective: in this displacement QP they are scaled by dt (module doc, "Units").
        W_base = dt * np.array([config.base_translation_weight] * 3 + [config.base_rotation_weight] * 3)
        WB = W_base[:, None] * self.B
        H0 = config.damping * np.eye(N_VARS)
        H0[N_BASE:, N_BASE:] += np.diag(config.joint_regularization_weight**2 + posture_w2)
        H0[:N_BASE, :N_BASE] += WB.T @ WB
        self._H0 = H0
        w_ee = np.array([config.position_weight] * 3 + [config.orientation_weight] * 3)
        self._w_ee2_stacked = np.tile(w_ee**2, 2)[:, None]
        self._posture_gain_w2 = config.posture_gain * posture_w2
        self._vdt = self.v_max * self.dt
        self._minus_vdt = -self._vdt
        # S (nv×N_VARS): Δq = S x.
        self.S = np.zeros((model.nv, N_VARS))
        self.S[:6, :N_BASE] = self.B
        self.S[self.idx_v, np.arange(N_BASE, N_VARS)] = 1.0
        torso_v = self.idx_v[:6]
        # The torso's tangent columns are contiguous in this model: a slice avoids a gather.
        contiguous = bool(np.all(np.diff(torso_v) == 1))
        self._torso_cols = slice(int(torso_v[0]), int(torso_v[-1]) + 1) if contiguous else torso_v
        # Buffers reused every cycle.
        self.H = np.zeros((N_VARS, N_VARS))
        self.f = np.zeros(N_VARS)
        self._Jr = np.zeros((6, N_VARS))
        self._M = np.zeros((12, N_VARS))
        self._WM = np.zeros((12, N_VARS))
        self._e = np.zeros(12)
        self._r = np.zeros(12)
        n_general = 4
        self.A = np.zeros((n_general, N_VARS))
        self.upper = np.zeros(N_VARS + n_general)
        self.lower = np.zeros(N_VARS + n_general)
        self.sense = np.zeros(N_VARS + n_general, dtype=np.int32)
        self._full = np.zeros(N_VARS + n_general)
        # Wheel rows (constant): A_w [Δv, Δω] within ±θ̇_max dt.
        self.A[2:4, :N_BASE] = self.drive.wheel_matrix
        self.upper[N_VARS + 2 : N_VARS + 4] = self.wheel_v_max * self.dt
        self.lower[N_VARS + 2 : N_VARS + 4] = -self.wheel_v_max * self.dt
        # Base variables: bounded by the wheel rows; simple bounds only keep daqp's box finite.
        r, s = self.drive.wheel_radius, self.drive.wheel_separation
        v_base = np.array([r * self.wheel_v_max.max(), 2.0 * r * self.wheel_v_max.max() / s]) * self.dt
        self.upper[:N_BASE] = 2.0 * v_base if config.base_enabled else 0.0
        self.lower[:N_BASE] = -2.0 * v_base if config.base_enabled else 0.0
        self._base_upper = self.upper[:N_BASE].copy()
        self._base_lower = self.lower[:N_BASE].copy()
        # Acceleration windows: a_max per variable (base v, ω; torso; arms) and a_max dt² in x.
        self.base_acceleration_limits = np.array(
            [config.base_linear_acceleration_limit, config.base_yaw_acceleration_limit]
        )
        self.joint_acceleration_limits = np.array(
            [config.torso_acceleration_limit] * 6 + [config.arm_acceleration_limit] * (nj - 6)
        )
        self._acc_dt2 = np.concatenate([self.base_acceleration_limits, self.joint_acceleration_limits]) * self.dt**2
        self._x_prev = np.zeros(N_VARS)
        self._window = np.zeros(N_VARS)
        #: The position/velocity box of the last solve (x units), before the acceleration window.
        self.box_lower = np.zeros(N_VARS)
        self.box_upper = np.zeros(N_VARS)
        self.torso_limit = np.array([config.torso_base_limit_x_m, config.torso_base_limit_y_m])
        self.ee_poses = [pin.SE3.Identity(), pin.SE3.Identity()]
        self.torso_offset = np.zeros(2)
        self._torso_rel = np.zeros(2)
        self._previous_targets = [pin.SE3.Identity(), pin.SE3.Identity()]
        # p* of the torso–base bound: the offset at the nominal torso posture.
        q0 = pin.neutral(model)
        q0[self.idx_q[:6]] = config.torso_nominal
        self.forward(q0)
        self.torso_reference = self.torso_base_offset().copy()
        self._native: NativeQPAssembly | None = None
        #: "c" or "numpy": which assembly `solve` runs; `assembly_note` says why numpy, if so
        #: ("requested", or why the C could not be built).
        self.assembly = "numpy"
        self.assembly_note = "requested"
        if assembly != "numpy":
            try:
                self._native = self._bind_native()
                self.assembly, self.assembly_note = "c", ""
            except RuntimeError as exc:
                if assembly == "c":
                    raise
                self.assembly_note = str(exc)
        self.forward(q0)  # (the binding's check ran a forward pass of its own)

    def _bind_native(self) -> NativeQPAssembly:
        """The C assembly, bound to this solver's model, data, constants and buffers."""
        cfg = self.config
        constants = {
            "twist": self.B, "H0": self._H0, "w_ee2": self._w_ee2_stacked, "posture_gain_w2": self._posture_gain_w2,
            "q_nominal": self.q_nominal, "q_min": self.q_min, "q_max": self.q_max, "vdt": self._vdt,
            "base_lower": self._base_lower, "base_upper": self._base_upper, "acc_dt2": self._acc_dt2,
            "torso_limit": self.torso_limit, "torso_reference": self.torso_reference,
        }  # fmt: skip
        gains = {"ee_gain": cfg.ee_gain, "position_limit_gain": cfg.position_limit_gain, "dt": self.dt,
                 "torso_recovery": TORSO_RECOVERY_M}  # fmt: skip
        outputs = {
            "H": self.H, "f": self.f, "A": self.A, "upper": self.upper, "lower": self.lower, "box_lower": self.box_lower,
            "box_upper": self.box_upper, "e": self._e, "r": self._r, "M": self._M, "torso_offset": self.torso_offset,
            "torso_rel": self._torso_rel,
        }  # fmt: skip
        frames = (self.ee_frames[0], self.ee_frames[1], self.torso_frame, self.base_frame)
        return NativeQPAssembly(self.model, self.data, frames, self.idx_q, self.idx_v, constants, gains, outputs)

    # ------------------------------------------------------------------------------------------
    def forward(self, q: np.ndarray) -> None:
        """Kinematics at q: joint Jacobians and frame placements (call before `solve` / `ee_pose`)."""
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)

    def ee_pose(self, arm: int) -> pin.SE3:
        """Pose of end effector ``arm`` (0 left, 1 right) in the world (odom) frame after `forward`."""
        return self.data.oMf[self.ee_frames[arm]]

    def torso_base_offset(self) -> np.ndarray:
        """(x, y) of the torso frame's origin in the base frame, after `forward`."""
        base = self.data.oMf[self.base_frame]
        p = base.rotation.T @ (self.data.oMf[self.torso_frame].translation - base.translation)
        return p[:2]

    def reduce(self, J: np.ndarray, out: np.ndarray) -> np.ndarray:
        """J (k×nv) → J S (k×N_VARS): base columns through B, joint columns selected."""
        return np.matmul(J, self.S, out=out)

    def solve(
        self,
        q: np.ndarray,
        target_positions: np.ndarray,
        target_rotations: np.ndarray,
        feedforward: bool = False,
        restart: bool = True,
        previous_velocity: np.ndarray | None = None,
    ) -> IKResult:
        """Velocities u (N_VARS,) toward the targets (2,3) / (2,3,3) in the world (odom) frame.

        With ``feedforward`` each target's body displacement since the previous call,
        D = log₆(T_t,prev⁻¹ T_t), is fed forward so a moving target is followed without lag
        (``restart``: no previous target, D = 0). With ``previous_velocity`` (N_VARS,), the
        command of the previous cycle (zeros after a hold), every variable's change is bounded by
        its acceleration limit. Assumes `forward(q)` was called for this q.
        Never raises on a numerical failure: the result then has ``ok=False`` and a reason.
        """
        cfg = self.config
        native = self._native
        if native is not None:
            native.assemble(q, target_positions, target_rotations, feedforward, restart, previous_velocity)
            pos_err, ori_err = native.position_errors.copy(), native.orientation_errors.copy()
        else:
            pos_err, ori_err = self._assemble_numpy(q, target_positions, target_rotations, feedforward, restart,
                                                    previous_velocity)  # fmt: skip
        H, f = self.H, self.f
        t0 = time.perf_counter()
        try:
            x, _fval, exitflag, info = daqp.solve(
                H,
                f,
                self.A,
                self.upper,
                self.lower,
                self.sense,
                iter_limit=cfg.qp_iteration_limit,
                primal_tol=cfg.qp_primal_tolerance,
            )
            if exitflag == -1 and (self.upper[N_VARS : N_VARS + 2].min() < 0 or self.lower[N_VARS : N_VARS + 2].max() > 0):
                # Coming back into the torso box is infeasible (joints pinned): only forbid
                # moving further out, which x = 0 satisfies, and solve again.
                np.maximum(self.upper[N_VARS : N_VARS + 2], 0.0, out=self.upper[N_VARS : N_VARS + 2])
                np.minimum(self.lower[N_VARS : N_VARS + 2], 0.0, out=self.lower[N_VARS : N_VARS + 2])
                x, _fval, exitflag, info = daqp.solve(
                    H, f, self.A, self.upper, self.lower, self.sense,
                    iter_limit=cfg.qp_iteration_limit, primal_tol=cfg.qp_primal_tolerance,
                )  # fmt: skip
            if exitflag == -1 and previous_velocity is not None:
                # The acceleration window conflicts with the general rows: the box alone.
                self.lower[:N_VARS] = self.box_lower
                self.upper[:N_VARS] = self.box_upper
                x, _fval, exitflag, info = daqp.solve(
                    H, f, self.A, self.upper, self.lower, self.sense,
                    iter_limit=cfg.qp_iteration_limit, primal_tol=cfg.qp_primal_tolerance,
                )  # fmt: skip
        except Exception as exc:  # daqp raises on malformed input; report, never propagate
            return IKResult(False, np.zeros(N_VARS), f"QP solver error: {exc}", -99, time.perf_counter() - t0)
        solve_time = time.perf_counter() - t0
        iterations = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        if exitflag < 1:
            reason = f"QP failed: {_EXIT_FLAGS.get(int(exitflag), f'exit flag {exitflag}')}"
            return IKResult(False, np.zeros(N_VARS), reason, int(exitflag), solve_time, iterations, pos_err, ori_err)
        # 10 × daqp's primal tolerance: what daqp's own rounding leaves on an active bound.
        tol = 10.0 * cfg.qp_primal_tolerance
        if native is not None:
            verdict = native.finish(x, tol)
            velocity = native.velocity.copy()
        else:
            verdict, velocity = self._finish_numpy(np.asarray(x, dtype=float), tol)
        if verdict == NON_FINITE:
            return IKResult(False, np.zeros(N_VARS), "QP returned a non-finite solution", int(exitflag), solve_time)
        if verdict == OUTSIDE_BOUNDS:
            return IKResult(False, np.zeros(N_VARS), "QP solution violates its bounds", int(exitflag), solve_time)
        return IKResult(True, velocity, "", int(exitflag), solve_time, iterations, pos_err, ori_err)

    def _assemble_numpy(
        self,
        q: np.ndarray,
        target_positions: np.ndarray,
        target_rotations: np.ndarray,
        feedforward: bool,
        restart: bool,
        previous_velocity: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The QP of this cycle in the buffers (H, f, A, lower, upper, the box), with numpy and
        Pinocchio's Python API: the reference of `native_cycle.NativeQPAssembly`. Returns the end effectors'
        position and orientation errors."""
        model, data, cfg, dt = self.model, self.data, self.config, self.dt
        M, e, r = self._M, self._e, self._r
        pos_err = np.zeros(2)
        for k in range(2):
            T_ee = data.oMf[self.ee_frames[k]]
            T_target = pin.SE3(target_rotations[k], target_positions[k])
            T_bt = T_ee.actInv(T_target)
            rows = slice(6 * k, 6 * k + 6)
            e[rows] = pin.log6(T_bt).vector
            J = pin.getFrameJacobian(model, data, self.ee_frames[k], pin.ReferenceFrame.LOCAL)
            self.reduce(J, self._Jr)
            jlog = pin.Jlog6(T_bt.inverse())
            np.matmul(jlog, self._Jr, out=M[rows])
            # Desired change of the task: close α of the error, plus the target's own motion
            # seen from the end effector, Jlog₆(T_tb) Ad(T_bt) D.
            np.multiply(e[rows], cfg.ee_gain, out=r[rows])
            if feedforward:
                if not restart:
                    motion = pin.log6(self._previous_targets[k].actInv(T_target)).vector
                    r[rows] += jlog @ (T_bt.action @ motion)
                self._previous_targets[k] = T_target
            # ‖p_target − p_ee‖ = ‖R_eeᵀ (p_target − p_ee)‖, the translation of T_bt.
            p_bt = T_bt.translation
            pos_err[k] = math.sqrt(p_bt @ p_bt)
        # Both end effectors: ½‖W(M x − r)‖² → H = H₀ + Mᵀ W² M, f = −Mᵀ W² r
        np.multiply(self._w_ee2_stacked, M, out=self._WM)
        H = self.H
        np.matmul(M.T, self._WM, out=H)
        H += self._H0
        f = self.f
        np.matmul(self._WM.T, r, out=f)
        f *= -1.0
        # Orientation error ‖Log(R_eeᵀ R_target)‖: the angular part of log₆ is Log of the rotation.
        w, w2 = e[3:6], e[9:12]
        ori_err = np.array([math.sqrt(w @ w), math.sqrt(w2 @ w2)])
        q_j = q[self.idx_q]
        # Postures: ½ w² ‖Δq − α (q* − q)‖² → f −= α w² (q* − q)
        f[N_BASE:] -= self._posture_gain_w2 * (self.q_nominal - q_j)
        # Joint bounds: position (pink's gain) ∩ velocity; keep lower ≤ upper when q is outside.
        lo = self.lower[N_BASE:N_VARS]
        hi = self.upper[N_BASE:N_VARS]
        np.subtract(self.q_min, q_j, out=lo)
        lo *= cfg.position_limit_gain
        np.subtract(self.q_max, q_j, out=hi)
        hi *= cfg.position_limit_gain
        np.maximum(lo, self._minus_vdt, out=lo)
        np.minimum(lo, self._vdt, out=lo)
        np.minimum(hi, self._vdt, out=hi)
        np.maximum(hi, lo, out=hi)
        self.upper[:N_BASE] = self._base_upper
        self.lower[:N_BASE] = self._base_lower
        box_lo, box_hi = self.box_lower, self.box_upper
        box_lo[:] = self.lower[:N_VARS]
        box_hi[:] = self.upper[:N_VARS]
        if previous_velocity is not None:
            # |x − x₀| ≤ a_max dt², clipped into the box: lo = clip(x₀ − d, box), hi = clip(x₀ + d, box).
            np.multiply(previous_velocity, dt, out=self._x_prev)
            # (np.maximum then np.minimum: np.clip's own arithmetic, without its Python wrapper.)
            lower, upper = self.lower[:N_VARS], self.upper[:N_VARS]
            np.subtract(self._x_prev, self._acc_dt2, out=self._window)
            np.maximum(self._window, box_lo, out=lower)
            np.minimum(lower, box_hi, out=lower)
            np.add(self._x_prev, self._acc_dt2, out=self._window)
            np.maximum(self._window, box_lo, out=upper)
            np.minimum(upper, box_hi, out=upper)
        # Torso–base displacement rows. The base moves torso and base alike and the arms sit
        # above the torso frame: only the torso joints change the offset.
        base = data.oMf[self.base_frame]
        Rb_xy = base.rotation.T[:2]  # base x, y axes in the world
        p = self.torso_offset
        np.matmul(Rb_xy, data.oMf[self.torso_frame].translation - base.translation, out=p)
        J_t = pin.getFrameJacobian(model, data, self.torso_frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        np.matmul(Rb_xy, J_t[:3, self._torso_cols], out=self.A[0:2, self._torso])
        p = np.subtract(p, self.torso_reference, out=self._torso_rel)
        # Outside the box (the linearization lets it creep out by a fraction of a mm per cycle)
        # the bound asks to come back by up to TORSO_RECOVERY_M per cycle.
        np.maximum(self.torso_limit - p, -TORSO_RECOVERY_M, out=self.upper[N_VARS : N_VARS + 2])
        np.minimum(-self.torso_limit - p, TORSO_RECOVERY_M, out=self.lower[N_VARS : N_VARS + 2])
        return pos_err, ori_err

    def _finish_numpy(self, x: np.ndarray, tol: float) -> tuple[int, np.ndarray]:
        """(`USABLE`, u) with x clipped into its bounds and u = x / dt, or (`NON_FINITE` /
        `OUTSIDE_BOUNDS`, x): daqp's solution checked against the bounds now in the buffers."""
        full = self._full
        full[:N_VARS] = x
        np.matmul(self.A, x, out=full[N_VARS:])
        # max() of a NaN is NaN and NaN > tol is False: test finiteness on the sum first.
        if not math.isfinite(float(full.sum())):
            return NON_FINITE, x
        if float((self.lower - full).max()) > tol or float((full - self.upper).max()) > tol:
            return OUTSIDE_BOUNDS, x
        np.maximum(x, self.lower[:N_VARS], out=x)
        np.minimum(x, self.upper[:N_VARS], out=x)
        return USABLE, x / self.dt
