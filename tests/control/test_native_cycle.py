"""The C assembly of the IK's QP (`mof_core.control.native_cycle`): its log₆ and Jlog₆ against a
50-digit reference and Pinocchio, the whole QP and solution against the numpy assembly over
random configurations and targets, the solution checks, the refusal of a binding that reads the
wrong memory, and the fall-back to numpy where the C cannot be built."""

from __future__ import annotations

from dataclasses import dataclass, field

import mpmath
import numpy as np
import pinocchio as pin
import pytest

from mof_core import native
from mof_core.control import native_cycle
from mof_core.control.admittance import Admittance
from mof_core.control.chunk import DecodedChunk
from mof_core.control.config import AdmittanceConfig, ControllerConfig, IKConfig, SchedulerConfig
from mof_core.control.controller import WholeBodyController
from mof_core.control.ik_qp import N_VARS, NON_FINITE, OUTSIDE_BOUNDS, USABLE, WholeBodyIK
from mof_core.control.lowpass import PoseLowPass, VectorLowPass
from mof_core.control.scheduler import VALUES, TargetQueue
from tests.control.helpers import (
    KinematicRobot,
    chunk_from_poses,
    ee_poses,
    home_positions,
    pinocchio_model,
    translated,
)
from tests.control.test_ik_qp import random_configuration, random_targets

pytestmark = pytest.mark.skipif(native_cycle.library() is None, reason=f"no C assembly: {native_cycle.unavailable_reason()}")

DT = 0.01
#: angles where the closed forms cancel (below 0.3), round π, and in between
ANGLES = [0.0, 1e-9, 1e-6, 1e-4, 1e-3, 3e-3, 0.01, 0.1, 0.299, 0.301, 1.0, 2.09, 2.1, 3.0, 3.1, np.pi - 1e-5, np.pi - 1e-7]


def reference_jlog6(w: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Jlog₆ at (Exp(w), p) from its closed form in 50-digit arithmetic: [[A, C A], [0, A]],
    A = α I + β w wᵀ + [w]ₓ/2, C = v wᵀ + β w pᵀ + β (w·p) I + [p]ₓ/2, v = γ (w·p) w − (θ² γ + 2β) p."""
    with mpmath.workdps(50):
        wm, pm = mpmath.matrix([mpmath.mpf(float(x)) for x in w]), mpmath.matrix([mpmath.mpf(float(x)) for x in p])
        theta = mpmath.norm(wm)
        alpha = theta / 2 * mpmath.cot(theta / 2)
        beta = (1 - alpha) / theta**2
        gamma = -2 / theta**4 + (1 + mpmath.sin(theta) / theta) / (2 * theta**2 * (1 - mpmath.cos(theta)))

        def skew(a: mpmath.matrix) -> mpmath.matrix:
            return mpmath.matrix([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])

        wp = (wm.T * pm)[0]
        A = alpha * mpmath.eye(3) + beta * wm * wm.T + skew(wm) / 2
        v = gamma * wp * wm - (theta**2 * gamma + 2 * beta) * pm
        C = v * wm.T + beta * wm * pm.T + beta * wp * mpmath.eye(3) + skew(pm) / 2
        out = np.zeros((6, 6))
        out[:3, :3] = out[3:, 3:] = np.array(A.tolist(), dtype=float)
        out[:3, 3:] = np.array((C * A).tolist(), dtype=float)
        return out


def reference_log6(w: np.ndarray, p: np.ndarray) -> np.ndarray:
    """log₆ at (Exp(w), p) in 50-digit arithmetic: (α p − w × p / 2 + β (w·p) w, w)."""
    with mpmath.workdps(50):
        wm, pm = mpmath.matrix([mpmath.mpf(float(x)) for x in w]), mpmath.matrix([mpmath.mpf(float(x)) for x in p])
        theta = mpmath.norm(wm)
        alpha = theta / 2 * mpmath.cot(theta / 2) if theta > 0 else mpmath.mpf(1)
        beta = (1 - alpha) / theta**2 if theta > 0 else mpmath.mpf(1) / 12
        cross = mpmath.matrix([wm[1] * pm[2] - wm[2] * pm[1], wm[2] * pm[0] - wm[0] * pm[2], wm[0] * pm[1] - wm[1] * pm[0]])
        linear = alpha * pm - cross / 2 + beta * (wm.T * pm)[0] * wm
        return np.array([float(x) for x in linear] + [float(x) for x in w])


@pytest.mark.parametrize("theta", ANGLES)
def test_log6_and_jlog6_equal_the_50_digit_closed_forms(theta: float) -> None:
    rng = np.random.default_rng(int(theta * 1e6) % 2**32)
    for _ in range(5):
        axis = rng.normal(size=3)
        w = theta * axis / np.linalg.norm(axis)
        R, p = pin.exp3(w), rng.normal(size=3)
        # (the rounding of Exp moves the log by ~1e-16; near π the axis comes from R's symmetric
        # part: an axial-part formula would be off by ~1e-16 / sin θ there)
        np.testing.assert_allclose(native_cycle.log6(R, p), reference_log6(w, p), rtol=0, atol=2e-14)
        if theta > 0.0:
            np.testing.assert_allclose(native_cycle.jlog6(R, p), reference_jlog6(w, p), rtol=0, atol=5e-14)


@pytest.mark.parametrize("theta", ANGLES)
def test_log6_and_jlog6_agree_with_pinocchio(theta: float) -> None:
    """Agreement with pin.log6 / pin.Jlog6 to round-off, except Pinocchio's Jlog₆ between its
    series (θ < 1.2·10⁻⁴) and θ ≈ 0.01, where its closed form loses ~10⁻⁸ (the 50-digit test
    above shows which of the two is right there)."""
    rng = np.random.default_rng(7 + int(theta * 1e6) % 2**32)
    jlog_atol = 1e-6 if 1e-4 < theta < 0.01 else 1e-12
    for _ in range(5):
        axis = rng.normal(size=3)
        T = pin.SE3(pin.exp3(theta * axis / np.linalg.norm(axis)), rng.normal(size=3))
        np.testing.assert_allclose(native_cycle.log6(T.rotation, T.translation), pin.log6(T).vector, atol=1e-12)
        np.testing.assert_allclose(native_cycle.jlog6(T.rotation, T.translation), pin.Jlog6(T), atol=jlog_atol)


def test_log6_refuses_wrong_shapes() -> None:
    with pytest.raises(ValueError, match="3x3"):
        native_cycle.log6(np.eye(4), np.zeros(3))


BUFFERS = ("H", "f", "A", "upper", "lower", "box_lower", "box_upper", "_e", "_r", "_M", "torso_offset", "_torso_rel")


@pytest.mark.parametrize("cfg", [IKConfig(), IKConfig(arm_posture_weight=3.0, ee_gain=0.6, posture_gain=0.4, base_enabled=False)])
def test_the_qp_and_its_solution_equal_the_numpy_assembly(cfg: IKConfig) -> None:
    """300 random configurations (the base anywhere, some joints near their limits), targets up
    to 0.3 m / 1.2 rad away, with and without feed-forward, restarts and the acceleration window:
    every buffer the QP is read from, the errors and the solved velocities agree."""
    model = pinocchio_model()
    c, reference = WholeBodyIK(model, cfg, DT, "c"), WholeBodyIK(model, cfg, DT, "numpy")
    assert (c.assembly, reference.assembly) == ("c", "numpy")
    rng = np.random.default_rng(3)
    solved = 0
    for trial in range(300):
        q = random_configuration(model, rng, margin=0.0 if trial % 4 else 0.002)
        c.forward(q)
        reference.forward(q)
        tp, tr = random_targets(c, rng, scale=0.3 if trial % 3 == 0 else 0.02)
        previous = rng.normal(scale=0.2, size=N_VARS) if trial % 2 else None
        feedforward, restart = trial % 3 != 1, trial % 7 == 0
        a = c.solve(q, tp, tr, feedforward, restart, previous)
        b = reference.solve(q, tp, tr, feedforward, restart, previous)
        for name in BUFFERS:
            x, y = getattr(c, name), getattr(reference, name)
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-11 * max(1.0, float(np.abs(y).max())), err_msg=name)
        assert (a.ok, a.reason, a.exitflag) == (b.ok, b.reason, b.exitflag)
        np.testing.assert_allclose(a.position_errors, b.position_errors, atol=1e-14)
        np.testing.assert_allclose(a.orientation_errors, b.orientation_errors, atol=1e-13)
        np.testing.assert_allclose(a.velocity, b.velocity, atol=1e-7)
        solved += a.ok
    assert solved > 250


def test_finish_checks_the_solution_as_the_numpy_path_does() -> None:
    model = pinocchio_model()
    ik = WholeBodyIK(model, IKConfig(), DT, "c")
    assert ik._native is not None
    rng = np.random.default_rng(4)
    q = random_configuration(model, rng, margin=0.05)
    ik.forward(q)
    result = ik.solve(q, *random_targets(ik, rng, 0.02))
    assert result.ok, result.reason
    x = result.velocity * DT
    tol = 10.0 * ik.config.qp_primal_tolerance
    cases = {
        "solution": (x, USABLE),
        "an arm joint a hair over its bound (clipped)": (np.where(np.arange(N_VARS) == 12, ik.upper[12] + 0.5 * tol, x), USABLE),
        "an arm joint over its bound": (np.where(np.arange(N_VARS) == 12, ik.upper[12] + 2 * tol, x), OUTSIDE_BOUNDS),
        "over a wheel row": (np.where(np.arange(N_VARS) == 0, 10.0, x), OUTSIDE_BOUNDS),
        "NaN": (np.where(np.arange(N_VARS) == 3, np.nan, x), NON_FINITE),
        "infinite": (np.where(np.arange(N_VARS) == 9, -np.inf, x), NON_FINITE),
        "finite, but its wheel rows overflow": (np.where(np.arange(N_VARS) == 0, 1e308, x), NON_FINITE),
    }
    for name, (candidate, verdict) in cases.items():
        with np.errstate(invalid="ignore", over="ignore"):  # the reference's product with a NaN, inf, 1e308
            numpy_verdict, numpy_velocity = ik._finish_numpy(candidate.copy(), tol)
        assert ik._native.finish(candidate, tol) == numpy_verdict == verdict, name
        if verdict == USABLE:
            np.testing.assert_array_equal(ik._native.velocity, numpy_velocity, err_msg=name)


def test_a_binding_that_reads_the_wrong_memory_is_refused() -> None:
    ik = WholeBodyIK(pinocchio_model(), IKConfig(), DT, "c")
    native_assembly = ik._native
    assert native_assembly is not None
    native_assembly._check_binding()  # the real binding passes
    elsewhere = np.zeros(12)
    native_assembly._problem.base_pose = native_cycle._pointer(elsewhere)
    with pytest.raises(RuntimeError, match="not where the C assembly reads them"):
        native_assembly._check_binding()
    model = pinocchio_model()
    fresh = WholeBodyIK(model, IKConfig(), DT, "numpy")
    bound = WholeBodyIK(model, IKConfig(), DT, "c")
    assert bound._native is not None
    constants = dict(bound._native._constants)
    del constants["H0"]
    with pytest.raises(ValueError, match=r"constants: missing \['H0'\]"):
        native_cycle.NativeQPAssembly(model, fresh.data, bound._native.frames, fresh.idx_q, fresh.idx_v, constants,
                                     {}, {})  # fmt: skip


def test_without_the_library_auto_falls_back_to_numpy_and_c_refuses(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(native.DISABLE_VARIABLE, "1")
    monkeypatch.setattr(native_cycle, "_LIBRARY", native.LazyLibrary(lambda: pytest.fail("built while disabled")))
    ik = WholeBodyIK(pinocchio_model(), IKConfig(), DT)
    assert ik.assembly == "numpy" and "MOF_DISABLE_KERNEL" in ik.assembly_note
    with pytest.raises(RuntimeError, match="MOF_DISABLE_KERNEL"):
        WholeBodyIK(pinocchio_model(), IKConfig(), DT, "c")
    with pytest.raises(ValueError, match="assembly must be one of"):
        WholeBodyIK(pinocchio_model(), IKConfig(), DT, "fortran")


@pytest.mark.parametrize("wrench_filter_hz", [0.0, 5.0])
def test_the_controller_commands_the_same_with_either_assembly(wrench_filter_hz: float) -> None:
    """Two controllers, one with the C cycle (QP and target chain), one with numpy, each driving
    its kinematic robot for 400 cycles after hands that move 5 cm/s ahead and sideways while
    the wrists feel a varying wrench (the admittance yields): the commands agree all along."""
    model = pinocchio_model()
    config = ControllerConfig(admittance=AdmittanceConfig(wrench_filter_hz=wrench_filter_hz))
    left, right = ee_poses(model, home_positions())
    speed = np.array([0.05, 0.03, -0.02])
    chunk = chunk_from_poses(0.0, lambda i: (translated(left, speed * 0.2 * i), translated(right, -speed * 0.2 * i)))
    pairs = [(controller, KinematicRobot(controller)) for controller in
             (WholeBodyController(config, model, assembly=a) for a in ("c", "numpy"))]  # fmt: skip
    assert [c.ik.assembly for c, _ in pairs] == ["c", "numpy"]
    assert pairs[0][0]._native_targets is not None and pairs[1][0]._native_targets is None
    for controller, robot in pairs:
        robot.feed(0.0)
        controller.step(0.0)
        assert controller.submit_chunk(chunk, 0.0) == ""
    worst, t = 0.0, 0.0
    outputs: list[np.ndarray] = []
    for n in range(400):
        t += DT
        outputs = []
        for controller, robot in pairs:
            robot.force[:] = [[8.0 * np.sin(0.05 * n), 3.0, -5.0], [-4.0, 6.0 * np.cos(0.03 * n), 2.0]]
            robot.torque[:] = [[0.3, -0.2 * np.sin(0.04 * n), 0.1], [0.0, 0.2, -0.3]]
            robot.feed(t)
            out = controller.step(t)
            assert out.status.mode == "tracking", out.status.reason
            outputs.append(np.concatenate([out.velocity, out.target_positions.ravel(), out.target_rotations.ravel()]))
            robot.apply(out, DT)
        worst = max(worst, float(np.abs(outputs[0] - outputs[1]).max()))
    offset = pairs[0][0].admittance[0].offset
    assert np.linalg.norm(offset[:3]) > 0.01  # the admittance moved the targets
    assert 0.0 < np.abs(outputs[0]).max() and worst < 1e-8


@pytest.mark.parametrize("theta", [0.0, 1e-12, 1e-6, 9.9e-5, 1.01e-4, 0.01, 1.0, 3.0, np.pi])
def test_exp3_equals_pinocchios(theta: float) -> None:
    rng = np.random.default_rng(11)
    for _ in range(5):
        axis = rng.normal(size=3)
        w = theta * axis / np.linalg.norm(axis)
        np.testing.assert_allclose(native_cycle.exp3(w), pin.exp3(w), rtol=0, atol=4e-16)


@dataclass
class ChainParts:
    """One set of the target chain's parts and buffers."""

    config: AdmittanceConfig
    filters: list[PoseLowPass] = field(init=False)
    wrench_filters: list[VectorLowPass] | None = field(init=False)
    admittances: list[Admittance] = field(init=False)
    sampled_positions: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))
    sampled_rotations: np.ndarray = field(default_factory=lambda: np.zeros((2, 3, 3)))
    wrenches: np.ndarray = field(default_factory=lambda: np.zeros((2, 6)))
    target_positions: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))
    target_rotations: np.ndarray = field(default_factory=lambda: np.zeros((2, 3, 3)))

    def __post_init__(self) -> None:
        self.filters = [PoseLowPass(1.0, DT) for _ in range(2)]
        hz = self.config.wrench_filter_hz
        self.wrench_filters = None if hz == 0 else [VectorLowPass(hz, DT, 6) for _ in range(2)]
        self.admittances = [Admittance(self.config, DT) for _ in range(2)]

    def chain_arguments(self, data: pin.Data, frames: tuple[int, int]) -> list[object]:
        return [self.filters, self.wrench_filters, self.admittances, data, frames, self.sampled_positions,
                self.sampled_rotations, self.wrenches, self.target_positions, self.target_rotations]  # fmt: skip


CHAIN_CONFIGS = {
    "paper": AdmittanceConfig(),
    "filtered-wrench-force-gain": AdmittanceConfig(wrench_filter_hz=5.0, force_gain=(0.01, 0.0, 0.02),
                                                   desired_wrench=(1.0, 0.0, -2.0, 0.0, 0.1, 0.0)),
    "disabled": AdmittanceConfig(enabled=False),
}  # fmt: skip


@pytest.mark.parametrize("name", CHAIN_CONFIGS)
def test_the_target_chain_equals_the_python_filters_and_admittance(name: str) -> None:
    """300 cycles of random targets and wrenches (up to ~500 N and 50 N·m, so the offsets hit
    their clipping norms) through the C chain and through PoseLowPass / VectorLowPass /
    Admittance themselves: every state and both commanded poses agree."""
    config = CHAIN_CONFIGS[name]
    model = pinocchio_model()
    data = model.createData()
    frames = (model.getFrameId("left_ee"), model.getFrameId("right_ee"))
    c, reference = ChainParts(config), ChainParts(config)
    chain = native_cycle.NativeTargetChain(*c.chain_arguments(data, frames))  # type: ignore[arg-type]
    rng = np.random.default_rng(12)
    clipped = 0
    for n in range(300):
        if n % 50 == 0:  # the arm moves: a new measured tool frame
            pin.framesForwardKinematics(model, data, random_configuration(model, rng, margin=0.05))
        positions = rng.normal(size=(2, 3))
        rotations = np.array([pin.exp3(rng.normal(size=3)) for _ in range(2)])
        wrenches = rng.normal(scale=[60.0] * 3 + [6.0] * 3, size=(2, 6)) * (3.0 if n % 7 == 0 else 1.0)
        for parts in (c, reference):
            parts.sampled_positions[:] = positions
            parts.sampled_rotations[:] = rotations
            parts.wrenches[:] = wrenches
            if n == 0:
                for k in range(2):
                    parts.filters[k].reset(positions[k] + 0.1, rotations[k].T)
                    if parts.wrench_filters is not None:
                        parts.wrench_filters[k].reset(np.zeros(6))
        assert chain.ready()
        chain.run()
        for k in range(2):
            filt, adm = reference.filters[k], reference.admittances[k]
            filt.update(positions[k], rotations[k])
            wrench = wrenches[k]
            if reference.wrench_filters is not None:
                reference.wrench_filters[k].update(wrench)
                wrench = reference.wrench_filters[k].value
            adm.update(wrench[:3], wrench[3:], data.oMf[frames[k]].rotation, filt.rotation)
            adm.apply(filt.position, filt.rotation, reference.target_positions[k], reference.target_rotations[k])
            for what, x, y in (("filter p", c.filters[k].position, filt.position),
                               ("filter R", c.filters[k].rotation, filt.rotation),
                               ("offset", c.admittances[k].offset, adm.offset)):  # fmt: skip
                # (random targets put the filter's relative rotation anywhere, near π too, where
                # Log amplifies the rounding of R by 1 / sin θ: 1e-12 between two exact methods)
                np.testing.assert_allclose(x, y, rtol=0, atol=1e-10, err_msg=f"{what}, arm {k}, cycle {n}")
            clipped += bool(np.isclose(np.linalg.norm(adm.offset[:3]), config.max_offset_translation_m))
        np.testing.assert_allclose(c.target_positions, reference.target_positions, rtol=0, atol=1e-10)
        np.testing.assert_allclose(c.target_rotations, reference.target_rotations, rtol=0, atol=1e-10)
    assert (clipped > 20) == config.enabled  # the clipping ran (and the disabled one never moved)


def test_the_target_chain_refuses_buffers_it_cannot_read() -> None:
    model = pinocchio_model()
    data = model.createData()
    frames = (model.getFrameId("left_ee"), model.getFrameId("right_ee"))
    args = ChainParts(AdmittanceConfig()).chain_arguments(data, frames)
    for index, value, message in (
        (7, np.zeros((2, 6), dtype=np.float32), "wrenches"),
        (6, np.zeros((2, 3, 3))[:, :, ::-1], "sampled_rotations"),
        (2, [Admittance(AdmittanceConfig(), DT), Admittance(AdmittanceConfig(stiffness_translational=(1.0, 1.0, 1.0)), DT)],
         "one configuration"),
    ):  # fmt: skip
        bad = list(args)
        bad[index] = value
        with pytest.raises(ValueError, match=message):
            native_cycle.NativeTargetChain(*bad)  # type: ignore[arg-type]
    unready = native_cycle.NativeTargetChain(*args)  # type: ignore[arg-type]
    assert not unready.ready()  # no filter has a state yet: the controller runs the Python chain


def _random_decoded(stamp: float, horizon: int, rng: np.random.Generator) -> DecodedChunk:
    rotations = np.array([[pin.exp3(rng.normal(size=3)) for _ in range(2)] for _ in range(horizon)])
    return DecodedChunk(stamp, stamp + 0.2 * np.arange(horizon), rng.normal(size=(horizon, 2, 3)), rotations,
                        rng.uniform(size=(horizon, 2)), rng.normal(size=(horizon, 3)) if horizon > 1 else None)  # fmt: skip


def test_the_chains_sample_equals_the_schedulers() -> None:
    """`run_sampled` against `TargetQueue.sample` on queues of random chunks: across replacing
    submits, drops of past actions, the ends held, a one-action chunk, a cleared queue."""
    model = pinocchio_model()
    data = model.createData()
    frames = (model.getFrameId("left_ee"), model.getFrameId("right_ee"))
    values = np.zeros(VALUES)
    parts = ChainParts(AdmittanceConfig())
    parts.sampled_positions = values[:6].reshape(2, 3)
    chain = native_cycle.NativeTargetChain(*parts.chain_arguments(data, frames))  # type: ignore[arg-type]
    for k in range(2):
        parts.filters[k].reset(np.zeros(3), np.eye(3))
    queue = TargetQueue(SchedulerConfig())
    rng = np.random.default_rng(13)
    reference_values, reference_rotations = np.zeros(VALUES), np.zeros((2, 3, 3))
    checked = 0
    single = 0
    for stamp, horizon in ((0.0, 16), (1.6, 16), (3.3, 1), (3.6, 16)):
        if horizon == 1:
            queue.clear()
        queue.submit(_random_decoded(stamp, horizon, rng), stamp)
        for now in stamp + np.arange(0.0, 1.7 if horizon > 1 else 0.3, 0.01):
            if stamp == 3.6:
                queue.drop_past(now)
            single += len(queue) == 1
            queue.sample(now, reference_values, reference_rotations)
            chain.run_sampled(queue, now, values)
            omegas = queue.omegas.ctypes.data if len(queue) > 1 else None  # (taken again after a drop)
            assert queue.addresses() == (queue._values.ctypes.data, queue._deltas.ctypes.data,
                                         queue.rotations.ctypes.data, omegas)  # fmt: skip
            np.testing.assert_allclose(values, reference_values, rtol=0, atol=1e-15, equal_nan=True)
            np.testing.assert_allclose(parts.sampled_rotations, reference_rotations, rtol=0, atol=2e-15)
            checked += 1
    assert checked > 400 and single > 20
    with pytest.raises(ValueError, match="begin with the sampled positions"):
        chain.run_sampled(queue, 4.0, np.zeros(VALUES))
    with pytest.raises(LookupError):
        chain.run_sampled(TargetQueue(SchedulerConfig()), 0.0, values)
