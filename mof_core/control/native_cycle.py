"""The control cycle's arithmetic in C: the IK's QP assembly and the target chain, beside their
Python implementations (the references, and what runs where no C compiler is).

Why: on a 2-vCPU AMD Zen 3 (stop 26, docs/controller.md) the numpy assembly of
`ik_qp.WholeBodyIK.solve` took ~170 µs of a ~320 µs back-to-back cycle, in ~100 numpy and
Pinocchio calls of 1–8 µs each (daqp's own solve is ~17 µs of it), and the filters, the
admittance and the commanded pose another ~60 µs the same way. Paced at 100 Hz, as
controller_node runs, each of those calls finds the caches cold: the cycle took ~900 µs. Each
stage is now one C call that reads Pinocchio's results in place and writes into the very buffers
the Python code fills, so daqp, the retries, the filters' and admittances' ``reset`` and every
reader of that state are unchanged.

`NativeQPAssembly` (for `WholeBodyIK`) reads, bound once:

* ``data.J`` after ``pin.computeJointJacobians`` (6 × nv, column-major, each joint's column a
  spatial motion in the world frame: linear at the world origin, then angular) and the
  placements ``data.oMf`` of the two end effectors, the torso and the base frame (rotation
  column-major, then translation; Pinocchio's ``SE3`` storage). Both are views into
  ``pinocchio.Data``, whose storage does not move after its creation; the binding checks at
  construction that the pointers read what Pinocchio's API returns, and refuses otherwise.
* a frame's Jacobian is that of pin.getFrameJacobian: for the columns of the joints that support
  the frame's parent joint (others are zero), ``LOCAL``: (Rᵀ(v − p × ω), Rᵀω) with (R, p) the
  frame's placement; ``LOCAL_WORLD_ALIGNED``: (v − p × ω, ω).

and computes (`ik_qp` module doc has the objective and constraints), per end effector k:
T_bt = T_ee⁻¹ T_target, e_k = log₆(T_bt), J_k = Jlog₆(T_bt⁻¹) · ᵇJ_ee S, r_k = α e_k (+ the
target's feed-forward Jlog₆(T_bt⁻¹) Ad(T_bt) log₆(T_prev⁻¹ T_target)), then
H = H₀ + Σ_k J_kᵀ W² J_k, f = −Σ_k J_kᵀ W² r_k − posture term, the joint box, the acceleration
window, the torso–base rows; and after daqp (`finish`) the same checks of its solution as the
numpy path (finite, within the bounds to 10 × the primal tolerance), clipped into the bounds.

`NativeTargetChain` (for `WholeBodyController`) is, per arm, `lowpass.PoseLowPass.update`
(p += β (p_in − p), R ← R Exp(β Log(Rᵀ R_in))), the optional wrench filter, `Admittance.update`
(x ← x_ss + (x − x_ss) e^{−K dt / D}, norms clipped) and `Admittance.apply` (p = p_ref + R_ref x,
R = R_ref Exp(θ)), in place on those objects' state arrays.

log₃, log₆, Jlog₆ and Exp follow Pinocchio's formulas (so results agree to round-off; tests
compare them with ``pin.log6`` / ``pin.Jlog6`` / ``pin.exp3``, with 50-digit references, and both
stages with their Python code), with choices of our own: θ = atan2(‖a‖, (tr R − 1)/2) with a the
axial part of R (accurate at every angle), the axis from the symmetric part of R when θ > 2π/3
(where a is small), and the Taylor series of β(θ) = 1/θ² − cot(θ/2)/(2θ) and of β′(θ)/θ below
θ = 0.3, where the closed forms cancel (β′/θ loses 2/θ⁴ against 2/θ⁴; Pinocchio switches only
at θ ≈ 1.2·10⁻⁴, and its Jlog₆ is off by up to 4·10⁻⁸ at θ ≈ 10⁻³, ours by 10⁻¹⁶).

The library is plain C (``-O3``, no ``-march=native``, no fast-math: IEEE arithmetic, every sum
in its written order), built and cached like the policy's kernels (`mof_core.native`); without
a compiler, or with ``MOF_DISABLE_KERNEL`` set, `WholeBodyIK` assembles with numpy and the
controller runs its Python chain (``WholeBodyIK.assembly`` says which, and why).
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from mof_core import native
from mof_core.control.admittance import Admittance
from mof_core.control.lowpass import PoseLowPass, VectorLowPass
from mof_core.control.scheduler import VALUES, TargetQueue

SOURCE = r"""
#include <math.h>
#include <string.h>

typedef struct {
    long nv, nvars, njoints, ngeneral;
    const double *J;                       /* data.J: 6 x nv, column-major */
    const double *ee_pose[2];              /* data.oMf[ee]: R column-major (9), then p (3) */
    const double *torso_pose, *base_pose;
    const unsigned char *ee_support[2];    /* nv flags: the column moves the frame */
    const unsigned char *torso_support;
    const long *idx_q, *idx_v;             /* njoints */
    const double *twist;                   /* B: 6 x 2, row-major */
    const double *H0;                      /* nvars x nvars */
    const double *w_ee2;                   /* 12 */
    const double *posture_gain_w2, *q_nominal, *q_min, *q_max, *vdt;   /* njoints */
    const double *base_lower, *base_upper; /* 2 */
    const double *acc_dt2;                 /* nvars */
    const double *torso_limit, *torso_reference;  /* 2 */
    double ee_gain, position_limit_gain, dt, torso_recovery;
    const double *q, *target_p, *target_R, *u_prev;   /* inputs: nq, 2x3, 2x3x3 row-major, nvars */
    double *H, *f, *A, *upper, *lower, *box_lower, *box_upper;
    double *e, *r, *M, *pos_err, *ori_err, *torso_offset, *torso_rel;
    double *prev_target;                   /* 2 x 12: R row-major, then p */
    double *x, *u;                         /* finish: daqp's solution in, the velocities out */
} mof_ik_problem;

/* a (row-major 3x3) times b */
static void mat3_mul(const double *a, const double *b, double *out) {
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            out[3 * i + j] = a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j];
}

/* a^T times b */
static void mat3_tmul(const double *a, const double *b, double *out) {
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            out[3 * i + j] = a[i] * b[j] + a[3 + i] * b[3 + j] + a[6 + i] * b[6 + j];
}

static void mat3_vec(const double *a, const double *v, double *out) {
    for (int i = 0; i < 3; ++i) out[i] = a[3 * i] * v[0] + a[3 * i + 1] * v[1] + a[3 * i + 2] * v[2];
}

static void mat3_tvec(const double *a, const double *v, double *out) {
    for (int i = 0; i < 3; ++i) out[i] = a[i] * v[0] + a[3 + i] * v[1] + a[6 + i] * v[2];
}

static void cross3(const double *a, const double *b, double *out) {
    out[0] = a[1] * b[2] - a[2] * b[1];
    out[1] = a[2] * b[0] - a[0] * b[2];
    out[2] = a[0] * b[1] - a[1] * b[0];
}

static double dot3(const double *a, const double *b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

/* Pinocchio's column-major placement -> row-major R and p */
static void read_pose(const double *pose, double *R, double *p) {
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) R[3 * i + j] = pose[3 * j + i];
        p[i] = pose[9 + i];
    }
}

/* log3: w = theta n with R = exp([w]x), theta in [0, pi]; returns theta */
static double log3(const double *R, double *w) {
    double a[3] = {0.5 * (R[7] - R[5]), 0.5 * (R[2] - R[6]), 0.5 * (R[3] - R[1])};
    double c = 0.5 * (R[0] + R[4] + R[8] - 1.0);
    double s = sqrt(dot3(a, a));
    double theta = atan2(s, c);
    if (c > -0.5) {
        /* a = sin(theta) n: well conditioned below 2 pi / 3 */
        double k = s > 0.0 ? theta / s : 1.0;
        for (int i = 0; i < 3; ++i) w[i] = k * a[i];
        return theta;
    }
    /* n n^T = (sym(R) - c I) / (1 - c): the largest diagonal entry gives n, a its sign */
    double one_c = 1.0 - c;
    int m = 0;
    if (R[4] > R[3 * m + m]) m = 1;
    if (R[8] > R[3 * m + m]) m = 2;
    double n[3];
    double nm = sqrt(fmax(R[3 * m + m] - c, 0.0) / one_c);
    for (int i = 0; i < 3; ++i)
        n[i] = i == m ? nm : 0.5 * (R[3 * m + i] + R[3 * i + m]) / (one_c * nm);
    double norm = sqrt(dot3(n, n));
    double sign = dot3(n, a) < 0.0 ? -1.0 : 1.0;
    for (int i = 0; i < 3; ++i) w[i] = sign * theta * n[i] / norm;
    return theta;
}

/* alpha = (theta/2) cot(theta/2), beta = (1 - alpha) / theta^2, gamma = beta'(theta) / theta */
static void log_coefficients(double theta, double *alpha, double *beta, double *gamma) {
    double t2 = theta * theta;
    double half = 0.5 * theta;
    *alpha = theta > 0.0 ? half * cos(half) / sin(half) : 1.0;
    if (theta < 0.3) {
        *beta = 1.0 / 12.0 + t2 * (1.0 / 720.0 + t2 * (1.0 / 30240.0 + t2 * (1.0 / 1209600.0 + t2 * (1.0 / 47900160.0))));
        *gamma = 1.0 / 360.0 + t2 * (1.0 / 7560.0 + t2 * (1.0 / 201600.0 + t2 * (1.0 / 5987520.0
                 + t2 * (691.0 / 130767436800.0 + t2 * (1.0 / 6227020800.0)))));
    } else {
        double sh = sin(half);
        double one_c = 2.0 * sh * sh;                 /* 1 - cos(theta) without cancellation */
        *beta = (1.0 - *alpha) / t2;
        *gamma = -2.0 / (t2 * t2) + (1.0 + sin(theta) / theta) / (2.0 * t2 * one_c);
    }
}

/* log6 of (R, p): (v, w), v = alpha p - w x p / 2 + beta (w . p) w */
static void log6(const double *R, const double *p, double *out) {
    double w[3], wxp[3];
    double alpha, beta, gamma;
    double theta = log3(R, w);
    log_coefficients(theta, &alpha, &beta, &gamma);
    cross3(w, p, wxp);
    double wp = dot3(w, p);
    for (int i = 0; i < 3; ++i) {
        out[i] = alpha * p[i] - 0.5 * wxp[i] + beta * wp * w[i];
        out[3 + i] = w[i];
    }
}

/* Jlog6 of (R, p), row-major 6x6: [[A, C A], [0, A]] with A = Jlog3(w) = alpha I + beta w w^T + [w]x / 2
   and C = v w^T + beta w p^T + beta (w . p) I + [p]x / 2, v = gamma (w . p) w - (theta^2 gamma + 2 beta) p */
static void jlog6(const double *R, const double *p, double *out) {
    double w[3], A[9], C[9], v[3];
    double alpha, beta, gamma;
    double theta = log3(R, w);
    log_coefficients(theta, &alpha, &beta, &gamma);
    double wp = dot3(w, p);
    for (int i = 0; i < 3; ++i) {
        v[i] = gamma * wp * w[i] - (theta * theta * gamma + 2.0 * beta) * p[i];
        for (int j = 0; j < 3; ++j) {
            A[3 * i + j] = beta * w[i] * w[j] + (i == j ? alpha : 0.0);
            C[3 * i + j] = v[i] * w[j] + beta * w[i] * p[j] + (i == j ? beta * wp : 0.0);
        }
    }
    A[1] -= 0.5 * w[2]; A[2] += 0.5 * w[1]; A[3] += 0.5 * w[2];
    A[5] -= 0.5 * w[0]; A[6] -= 0.5 * w[1]; A[7] += 0.5 * w[0];
    C[1] -= 0.5 * p[2]; C[2] += 0.5 * p[1]; C[3] += 0.5 * p[2];
    C[5] -= 0.5 * p[0]; C[6] -= 0.5 * p[1]; C[7] += 0.5 * p[0];
    double B[9];
    mat3_mul(C, A, B);
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            out[6 * i + j] = A[3 * i + j];
            out[6 * i + 3 + j] = B[3 * i + j];
            out[6 * (3 + i) + j] = 0.0;
            out[6 * (3 + i) + 3 + j] = A[3 * i + j];
        }
}

/* for the tests: R row-major, p, out (6) / (36) */
int mof_log6(const double *R, const double *p, double *out) { log6(R, p, out); return 0; }
int mof_jlog6(const double *R, const double *p, double *out) { jlog6(R, p, out); return 0; }

/* column c of a frame's Jacobian: LOCAL (R^T (v - p x w), R^T w) when R, else LOCAL_WORLD_ALIGNED */
static void frame_column(const mof_ik_problem *P, long c, const double *R, const double *p, double *out) {
    const double *col = P->J + 6 * c;
    double pxw[3], lin[3];
    cross3(p, col + 3, pxw);
    for (int i = 0; i < 3; ++i) lin[i] = col[i] - pxw[i];
    if (R) {
        mat3_tvec(R, lin, out);
        mat3_tvec(R, col + 3, out + 3);
    } else {
        memcpy(out, lin, sizeof lin);
        memcpy(out + 3, col + 3, 3 * sizeof(double));
    }
}

int mof_ik_assemble(mof_ik_problem *P, int feedforward, int restart, int accelerations) {
    const long n = P->nvars, nj = P->njoints;
    double Jr[6 * 64], jlog[36];
    if (n > 64) return -1;
    for (int k = 0; k < 2; ++k) {
        double Ree[9], pee[3], Rt[9], pt[3], Rbt[9], pbt[3], Rtb[9], ptb[3], d[3];
        read_pose(P->ee_pose[k], Ree, pee);
        memcpy(Rt, P->target_R + 9 * k, sizeof Rt);
        memcpy(pt, P->target_p + 3 * k, sizeof pt);
        /* T_bt = T_ee^-1 T_target, T_tb = T_bt^-1 */
        mat3_tmul(Ree, Rt, Rbt);
        for (int i = 0; i < 3; ++i) d[i] = pt[i] - pee[i];
        mat3_tvec(Ree, d, pbt);
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) Rtb[3 * i + j] = Rbt[3 * j + i];
        mat3_vec(Rtb, pbt, ptb);
        for (int i = 0; i < 3; ++i) ptb[i] = -ptb[i];
        double *e = P->e + 6 * k, *r = P->r + 6 * k;
        log6(Rbt, pbt, e);
        jlog6(Rtb, ptb, jlog);
        /* J S: the base's two variables through B, the joints' columns selected */
        const unsigned char *support = P->ee_support[k];
        double col[6];
        for (int i = 0; i < 6; ++i) Jr[n * i] = Jr[n * i + 1] = 0.0;
        for (long c = 0; c < 6; ++c) {
            frame_column(P, c, Ree, pee, col);
            for (int i = 0; i < 6; ++i) {
                Jr[n * i] += col[i] * P->twist[2 * c];
                Jr[n * i + 1] += col[i] * P->twist[2 * c + 1];
            }
        }
        for (long j = 0; j < nj; ++j) {
            long c = P->idx_v[j];
            if (support[c]) frame_column(P, c, Ree, pee, col);
            else memset(col, 0, sizeof col);
            for (int i = 0; i < 6; ++i) Jr[n * i + 2 + j] = col[i];
        }
        double *Mk = P->M + 6 * k * n;
        for (int i = 0; i < 6; ++i)
            for (long c = 0; c < n; ++c) {
                double s = 0.0;
                for (int l = 0; l < 6; ++l) s += jlog[6 * i + l] * Jr[n * l + c];
                Mk[n * i + c] = s;
            }
        for (int i = 0; i < 6; ++i) r[i] = e[i] * P->ee_gain;
        if (feedforward) {
            double *prev = P->prev_target + 12 * k;
            if (!restart) {
                /* the target's motion since the last cycle, seen from the end effector */
                double Rm[9], pm[3], motion[6], ad[6], Rw[3], pxRw[3];
                mat3_tmul(prev, Rt, Rm);
                for (int i = 0; i < 3; ++i) d[i] = pt[i] - prev[9 + i];
                mat3_tvec(prev, d, pm);
                log6(Rm, pm, motion);
                mat3_vec(Rbt, motion + 3, Rw);
                mat3_vec(Rbt, motion, ad);
                cross3(pbt, Rw, pxRw);
                for (int i = 0; i < 3; ++i) { ad[i] += pxRw[i]; ad[3 + i] = Rw[i]; }
                for (int i = 0; i < 6; ++i) {
                    double s = 0.0;
                    for (int l = 0; l < 6; ++l) s += jlog[6 * i + l] * ad[l];
                    r[i] += s;
                }
            }
            memcpy(prev, Rt, 9 * sizeof(double));
            memcpy(prev + 9, pt, 3 * sizeof(double));
        }
        P->pos_err[k] = sqrt(dot3(pbt, pbt));
        P->ori_err[k] = sqrt(dot3(e + 3, e + 3));
    }
    /* H = H0 + M^T W^2 M, f = -M^T W^2 r: rank-one updates row by row of M (contiguous, independent
       sums; a dot product per entry down M's columns was latency-bound, 5 us), upper triangle, mirrored */
    memcpy(P->H, P->H0, n * n * sizeof(double));
    for (long a = 0; a < n; ++a) P->f[a] = 0.0;
    for (int i = 0; i < 12; ++i) {
        const double *restrict Mi = P->M + n * i;
        for (long a = 0; a < n; ++a) {
            double wa = P->w_ee2[i] * Mi[a];
            double *restrict Ha = P->H + n * a;
            P->f[a] -= wa * P->r[i];
            for (long b = a; b < n; ++b) Ha[b] += wa * Mi[b];
        }
    }
    for (long a = 0; a < n; ++a)
        for (long b = 0; b < a; ++b) P->H[n * a + b] = P->H[n * b + a];
    /* postures; the joint box: position (pink's gain) within velocity, lower <= upper */
    for (long j = 0; j < nj; ++j) {
        double qj = P->q[P->idx_q[j]];
        P->f[2 + j] -= P->posture_gain_w2[j] * (P->q_nominal[j] - qj);
        double lo = (P->q_min[j] - qj) * P->position_limit_gain;
        double hi = (P->q_max[j] - qj) * P->position_limit_gain;
        lo = fmin(fmax(lo, -P->vdt[j]), P->vdt[j]);
        hi = fmax(fmin(hi, P->vdt[j]), lo);
        P->lower[2 + j] = lo;
        P->upper[2 + j] = hi;
    }
    for (int i = 0; i < 2; ++i) { P->lower[i] = P->base_lower[i]; P->upper[i] = P->base_upper[i]; }
    memcpy(P->box_lower, P->lower, n * sizeof(double));
    memcpy(P->box_upper, P->upper, n * sizeof(double));
    if (accelerations) {
        /* |x - x0| <= a_max dt^2 with x0 = u_prev dt, clipped into the box */
        for (long i = 0; i < n; ++i) {
            double x0 = P->u_prev[i] * P->dt;
            P->lower[i] = fmin(fmax(x0 - P->acc_dt2[i], P->box_lower[i]), P->box_upper[i]);
            P->upper[i] = fmin(fmax(x0 + P->acc_dt2[i], P->box_lower[i]), P->box_upper[i]);
        }
    }
    /* torso-base rows: only the torso joints move the torso frame relative to the base */
    double Rb[9], pb[3], Rto[9], pto[3], d[3];
    read_pose(P->base_pose, Rb, pb);
    read_pose(P->torso_pose, Rto, pto);
    for (int i = 0; i < 3; ++i) d[i] = pto[i] - pb[i];
    for (int a = 0; a < 2; ++a) {
        /* row a of Rb^T's first two rows: column a of Rb */
        P->torso_offset[a] = Rb[a] * d[0] + Rb[3 + a] * d[1] + Rb[6 + a] * d[2];
        for (long j = 0; j < 6; ++j) {
            long c = P->idx_v[j];
            double col[6] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0};
            if (P->torso_support[c]) frame_column(P, c, NULL, pto, col);
            P->A[n * a + 2 + j] = Rb[a] * col[0] + Rb[3 + a] * col[1] + Rb[6 + a] * col[2];
        }
        double rel = P->torso_offset[a] - P->torso_reference[a];
        P->torso_rel[a] = rel;
        P->upper[n + a] = fmax(P->torso_limit[a] - rel, -P->torso_recovery);
        P->lower[n + a] = fmin(-P->torso_limit[a] - rel, P->torso_recovery);
    }
    return 0;
}

/* daqp's x: 0 usable (clipped into the bounds, u = x / dt), 1 not finite, 2 outside the bounds by more than tol */
int mof_ik_finish(mof_ik_problem *P, double tol) {
    const long n = P->nvars, m = P->ngeneral;
    int finite = 1;
    double worst = -INFINITY;
    for (long i = 0; i < n; ++i) {
        double x = P->x[i];
        finite &= isfinite(x) != 0;
        worst = fmax(worst, fmax(P->lower[i] - x, x - P->upper[i]));
    }
    for (long g = 0; g < m; ++g) {
        double s = 0.0;
        for (long i = 0; i < n; ++i) s += P->A[n * g + i] * P->x[i];
        finite &= isfinite(s) != 0;
        worst = fmax(worst, fmax(P->lower[n + g] - s, s - P->upper[n + g]));
    }
    if (!finite) return 1;
    if (worst > tol) return 2;
    for (long i = 0; i < n; ++i) P->u[i] = fmin(fmax(P->x[i], P->lower[i]), P->upper[i]) / P->dt;
    return 0;
}

/* exp3: R = cos t I + (sin t / t) [w]x + ((1 - cos t) / t^2) w w^T, t = |w| */
static void exp3(const double *w, double *R) {
    double t2 = dot3(w, w), t = sqrt(t2), a, b, c;
    if (t < 1e-4) {
        a = 1.0 - t2 / 6.0;
        b = 0.5 - t2 / 24.0;
        c = 1.0 - 0.5 * t2;
    } else {
        double sh = sin(0.5 * t);
        a = sin(t) / t;
        b = 2.0 * sh * sh / t2;
        c = cos(t);
    }
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) R[3 * i + j] = b * w[i] * w[j] + (i == j ? c : 0.0);
    R[1] -= a * w[2]; R[2] += a * w[1]; R[3] += a * w[2];
    R[5] -= a * w[0]; R[6] -= a * w[1]; R[7] += a * w[0];
}

int mof_exp3(const double *w, double *R) { exp3(w, R); return 0; }

typedef struct {
    const double *ee_pose[2];              /* data.oMf[ee]: the measured tool frames */
    const double *input_p, *input_R;       /* 2x3, 2x3x3 row-major: the scheduler's sample */
    const double *wrench;                  /* 2x6: force, torque in the tool frame */
    double *filter_p[2], *filter_R[2];     /* PoseLowPass.position (3), .rotation (3x3 row-major) */
    double *wrench_filter[2];              /* VectorLowPass.value (6), NULL without the filter */
    double *offset[2];                     /* Admittance.offset (6) */
    const double *decay[2], *gain[2], *desired[2];   /* Admittance's per-axis constants (6) */
    double beta, wrench_beta, max_translation, max_rotation;
    long admittance;                       /* AdmittanceConfig.enabled */
    double *out_p, *out_R;                 /* ControlOutput.target_positions (2x3), target_rotations */
} mof_targets;

static void clip_norm(double *x, double limit) {
    double n2 = dot3(x, x);
    if (n2 > limit * limit) {
        double k = limit / sqrt(n2);
        for (int i = 0; i < 3; ++i) x[i] *= k;
    }
}

/* per arm: the 1 Hz filter (p += beta (p_in - p), R = R Exp(beta Log(R^T R_in))), the wrench filter,
   the admittance (offset = ss + (offset - ss) decay, ss = gain (wrench in the reference frame - desired),
   norms clipped), and the commanded pose p = p_ref + R_ref x, R = R_ref Exp(theta) */
/* the scheduler's sample (TargetQueue.sample) at row i of its queue, fraction s: the linear channels
   (11: both positions, grippers, look-at) v_i + s d_i into values, the rotations R_ik Exp(s w_ik) (the
   queue's only action's rotations when omegas is NULL) into T->input_R */
static void sample(mof_targets *T, const double *values, const double *deltas, const double *rotations,
                   const double *omegas, long i, double s, double *out_values) {
    for (int c = 0; c < 11; ++c) out_values[c] = deltas[11 * i + c] * s + values[11 * i + c];
    double *R_out = (double *)T->input_R;
    if (!omegas) {
        memcpy(R_out, rotations, 18 * sizeof(double));
        return;
    }
    for (int k = 0; k < 2; ++k) {
        double w[3], step[9];
        for (int j = 0; j < 3; ++j) w[j] = s * omegas[6 * i + 3 * k + j];
        exp3(w, step);
        mat3_mul(rotations + 18 * i + 9 * k, step, R_out + 9 * k);
    }
}

/* values NULL: the sample is in input_p / input_R already */
int mof_targets_run(mof_targets *T, const double *values, const double *deltas, const double *rotations,
                    const double *omegas, long segment, double fraction, double *out_values) {
    if (values) sample(T, values, deltas, rotations, omegas, segment, fraction, out_values);
    for (int k = 0; k < 2; ++k) {
        double *p = T->filter_p[k], *R = T->filter_R[k];
        const double *p_in = T->input_p + 3 * k, *R_in = T->input_R + 9 * k;
        double rel[9], v[3], step[9], Rn[9];
        for (int i = 0; i < 3; ++i) p[i] += T->beta * (p_in[i] - p[i]);
        mat3_tmul(R, R_in, rel);
        log3(rel, v);
        for (int i = 0; i < 3; ++i) v[i] *= T->beta;
        exp3(v, step);
        mat3_mul(R, step, Rn);
        memcpy(R, Rn, sizeof Rn);
        const double *wrench = T->wrench + 6 * k;
        if (T->wrench_filter[k]) {
            double *wf = T->wrench_filter[k];
            for (int i = 0; i < 6; ++i) wf[i] += T->wrench_beta * (wrench[i] - wf[i]);
            wrench = wf;
        }
        double *offset = T->offset[k];
        if (T->admittance) {
            double Ree[9], pee[3], ss[6];
            read_pose(T->ee_pose[k], Ree, pee);
            mat3_tmul(R, Ree, rel);            /* tool frame -> reference frame */
            mat3_vec(rel, wrench, ss);
            mat3_vec(rel, wrench + 3, ss + 3);
            for (int i = 0; i < 6; ++i) {
                ss[i] = (ss[i] - T->desired[k][i]) * T->gain[k][i];
                offset[i] = (offset[i] - ss[i]) * T->decay[k][i] + ss[i];
            }
            clip_norm(offset, T->max_translation);
            clip_norm(offset + 3, T->max_rotation);
        }
        double dx[3], turn[9];
        mat3_vec(R, offset, dx);
        for (int i = 0; i < 3; ++i) T->out_p[3 * k + i] = dx[i] + p[i];
        exp3(offset + 3, turn);
        mat3_mul(R, turn, T->out_R + 9 * k);
    }
    return 0;
}
"""

_P = ctypes.POINTER(ctypes.c_double)
_UC = ctypes.POINTER(ctypes.c_ubyte)
_L = ctypes.POINTER(ctypes.c_long)


class _Problem(ctypes.Structure):
    _fields_ = [
        ("nv", ctypes.c_long), ("nvars", ctypes.c_long), ("njoints", ctypes.c_long), ("ngeneral", ctypes.c_long),
        ("J", _P), ("ee_pose", _P * 2), ("torso_pose", _P), ("base_pose", _P),
        ("ee_support", _UC * 2), ("torso_support", _UC),
        ("idx_q", _L), ("idx_v", _L),
        ("twist", _P), ("H0", _P), ("w_ee2", _P),
        ("posture_gain_w2", _P), ("q_nominal", _P), ("q_min", _P), ("q_max", _P), ("vdt", _P),
        ("base_lower", _P), ("base_upper", _P), ("acc_dt2", _P),
        ("torso_limit", _P), ("torso_reference", _P),
        ("ee_gain", ctypes.c_double), ("position_limit_gain", ctypes.c_double), ("dt", ctypes.c_double),
        ("torso_recovery", ctypes.c_double),
        ("q", _P), ("target_p", _P), ("target_R", _P), ("u_prev", _P),
        ("H", _P), ("f", _P), ("A", _P), ("upper", _P), ("lower", _P), ("box_lower", _P), ("box_upper", _P),
        ("e", _P), ("r", _P), ("M", _P), ("pos_err", _P), ("ori_err", _P), ("torso_offset", _P), ("torso_rel", _P),
        ("prev_target", _P), ("x", _P), ("u", _P),
    ]  # fmt: skip


_FLAGS = ["-O3", "-shared", "-fPIC"]
_PROBLEM_P = ctypes.POINTER(_Problem)
_LIBRARY = native.LazyLibrary(
    lambda: native.build(
        SOURCE,
        "mof_control_cycle",
        _FLAGS,
        {
            "mof_ik_assemble": ([_PROBLEM_P, ctypes.c_int, ctypes.c_int, ctypes.c_int], ctypes.c_int),
            "mof_ik_finish": ([_PROBLEM_P, ctypes.c_double], ctypes.c_int),
            "mof_log6": ([ctypes.c_void_p] * 3, ctypes.c_int),
            "mof_jlog6": ([ctypes.c_void_p] * 3, ctypes.c_int),
            "mof_exp3": ([ctypes.c_void_p] * 2, ctypes.c_int),
            "mof_targets_run": ([ctypes.c_void_p] * 5 + [ctypes.c_long, ctypes.c_double, ctypes.c_void_p], ctypes.c_int),
        },
    )
)


def library() -> ctypes.CDLL | None:
    """The compiled assembly, or None where it cannot be built (`unavailable_reason` says why)."""
    return _LIBRARY.library()


def unavailable_reason() -> str:
    """Why `library` is None ("" when it is not)."""
    return "" if library() is not None else _LIBRARY.error or "unknown"


def _required_library(what: str) -> ctypes.CDLL:
    """`library`, or RuntimeError naming ``what`` and why it cannot run here."""
    lib = library()
    if lib is None:
        raise RuntimeError(f"the C {what} is not available: {unavailable_reason()}")
    return lib


def log6(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The C log₆ of (R, p) as (v, ω) (6,), for the tests (`pin.log6` is the reference)."""
    return _call("mof_log6", rotation, translation, 6)


def jlog6(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The C Jlog₆ of (R, p) (6×6), for the tests (`pin.Jlog6` is the reference)."""
    return _call("mof_jlog6", rotation, translation, 36).reshape(6, 6)


def _call(name: str, rotation: np.ndarray, translation: np.ndarray, size: int) -> np.ndarray:
    lib = _required_library("QP assembly")
    R = np.ascontiguousarray(rotation, dtype=np.float64)
    p = np.ascontiguousarray(translation, dtype=np.float64)
    if R.shape != (3, 3) or p.shape != (3,):
        raise ValueError(f"expected a 3x3 rotation and a 3-vector, got {R.shape} and {p.shape}")
    out = np.zeros(size)
    getattr(lib, name)(R.ctypes.data, p.ctypes.data, out.ctypes.data)
    return out


def _pointer(array: np.ndarray, ctype: type = ctypes.c_double) -> ctypes._Pointer:  # type: ignore[type-arg]
    # (Pinocchio's matrices are column-major: F-contiguous views; the C reads them so.)
    if not (array.flags["C_CONTIGUOUS"] or array.flags["F_CONTIGUOUS"]):
        raise ValueError("the C assembly binds contiguous arrays only")
    return ctypes.cast(array.ctypes.data, ctypes.POINTER(ctype))


def _support(model: pin.Model, frame: int) -> np.ndarray:
    """nv flags: the tangent columns of the joints that support the frame's parent joint."""
    flags = np.zeros(model.nv, dtype=np.uint8)
    for joint in model.supports[model.frames[frame].parentJoint]:
        if joint == 0:
            continue
        j = model.joints[joint]
        flags[j.idx_v : j.idx_v + j.nv] = 1
    return flags


#: the constant arrays the C reads (`NativeQPAssembly`'s ``constants``), in `ik_qp`'s names
CONSTANTS = ("twist", "H0", "w_ee2", "posture_gain_w2", "q_nominal", "q_min", "q_max", "vdt", "base_lower",
             "base_upper", "acc_dt2", "torso_limit", "torso_reference")  # fmt: skip
#: the scalars (``gains``)
GAINS = ("ee_gain", "position_limit_gain", "dt", "torso_recovery")
#: the buffers it writes (``outputs``): the QP daqp reads, and what `WholeBodyIK` reports
OUTPUTS = ("H", "f", "A", "upper", "lower", "box_lower", "box_upper", "e", "r", "M", "torso_offset", "torso_rel")


class NativeQPAssembly:
    """`ik_qp.WholeBodyIK`'s per-cycle QP assembly and solution check in C (module doc), bound to
    its Pinocchio model and data, the frames (left and right end effector, torso, base), the
    QP joints' ``idx_q`` / ``idx_v``, the `CONSTANTS` (copied), the `GAINS` and the `OUTPUTS`
    (written in place: they must stay the caller's buffers, contiguous float64). RuntimeError
    when the library cannot be built or Pinocchio's storage is not where the binding reads it;
    ValueError when a name is missing or unknown."""

    def __init__(
        self,
        model: pin.Model,
        data: pin.Data,
        frames: tuple[int, int, int, int],
        idx_q: np.ndarray,
        idx_v: np.ndarray,
        constants: dict[str, np.ndarray],
        gains: dict[str, float],
        outputs: dict[str, np.ndarray],
    ) -> None:
        for kind, given, expected in (("constants", constants, CONSTANTS), ("gains", gains, GAINS),
                                      ("outputs", outputs, OUTPUTS)):  # fmt: skip
            if set(given) != set(expected):
                raise ValueError(f"{kind}: missing {sorted(set(expected) - set(given))}, unknown {sorted(set(given) - set(expected))}")
        lib = _required_library("QP assembly")
        self._assemble = lib.mof_ik_assemble
        self._finish = lib.mof_ik_finish
        if model.joints[1].idx_v != 0 or model.joints[1].nv != 6:
            raise RuntimeError("the C assembly expects the free flyer on the first 6 tangent columns")
        self.model, self.data, self.frames = model, data, frames
        nvars, ngeneral = outputs["H"].shape[0], outputs["A"].shape[0]
        # Everything the struct points at stays referenced here (`_keep`): ctypes does not.
        self._keep: list[np.ndarray] = []
        P = _Problem()
        P.nv, P.nvars, P.njoints, P.ngeneral = model.nv, nvars, len(idx_q), ngeneral
        self._data_J = data.J  # a view into pinocchio.Data (checked below)
        P.J = _pointer(self._data_J)
        self._poses = [data.oMf[f] for f in frames]  # references into data.oMf
        pointers = [_pointer(pose.rotation) for pose in self._poses]
        for pose, pointer in zip(self._poses, pointers, strict=True):
            if pose.translation.ctypes.data != ctypes.cast(pointer, ctypes.c_void_p).value + 72:  # type: ignore[operator]
                raise RuntimeError("pinocchio.SE3's storage is not rotation then translation")
        P.ee_pose[0], P.ee_pose[1], P.torso_pose, P.base_pose = pointers
        supports = [self._hold(_support(model, f)) for f in frames[:3]]
        P.ee_support[0], P.ee_support[1], P.torso_support = (_pointer(s, ctypes.c_ubyte) for s in supports)
        self.idx_q = self._hold(np.asarray(idx_q, dtype=np.int_))
        P.idx_q = _pointer(self.idx_q, ctypes.c_long)
        P.idx_v = _pointer(self._hold(np.asarray(idx_v, dtype=np.int_)), ctypes.c_long)
        self._constants = {name: self._hold(np.array(value, dtype=np.float64).ravel()) for name, value in constants.items()}
        for name, value in self._constants.items():
            setattr(P, name, _pointer(value))
        for name, gain in gains.items():
            setattr(P, name, float(gain))
        # Inputs are copied into these (any layout the caller has).
        self.q = self._hold(np.zeros(model.nq))
        self.target_positions = self._hold(np.zeros((2, 3)))
        self.target_rotations = self._hold(np.zeros((2, 3, 3)))
        self.previous_velocity = self._hold(np.zeros(nvars))
        self.x = self._hold(np.zeros(nvars))
        #: after `finish`: the velocities of a usable solution
        self.velocity = self._hold(np.zeros(nvars))
        #: after `assemble`: ‖p_target − p_ee‖ and ‖Log(R_eeᵀ R_target)‖ per end effector
        self.position_errors = self._hold(np.zeros(2))
        self.orientation_errors = self._hold(np.zeros(2))
        # the previous targets before any: the identity, as the numpy assembly's
        self._prev_target = self._hold(np.tile(np.concatenate([np.eye(3).ravel(), np.zeros(3)]), (2, 1)))
        P.q, P.target_p, P.target_R = _pointer(self.q), _pointer(self.target_positions), _pointer(self.target_rotations)
        P.u_prev = _pointer(self.previous_velocity)
        written = dict(outputs) | {
            "pos_err": self.position_errors, "ori_err": self.orientation_errors, "prev_target": self._prev_target,
            "x": self.x, "u": self.velocity,
        }  # fmt: skip
        for name, array in written.items():
            _check_buffer(name, array, array.shape)
            setattr(P, name, _pointer(array))
        self._outputs = written  # the struct writes these: referenced as long as it lives
        self._problem = P
        self._ref = ctypes.byref(P)
        self._check_binding()

    def _hold(self, array: np.ndarray) -> np.ndarray:
        array = np.ascontiguousarray(array)
        self._keep.append(array)
        return array

    def _check_binding(self) -> None:
        """Read Pinocchio's storage through the pointers after a forward pass at a configuration
        away from the neutral one and compare with its API (a binding that reads anything else
        is refused, and the numpy assembly runs)."""
        model, data = self.model, self.data
        q = pin.neutral(model)
        q[:3] = (0.3, -0.2, 0.1)
        q[3:7] = pin.Quaternion(pin.exp3(np.array([0.1, -0.2, 0.7]))).coeffs()
        q[self.idx_q] = self._constants["q_nominal"] + 0.05
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        P = self._problem
        J = np.ctypeslib.as_array(P.J, shape=(model.nv * 6,)).reshape(model.nv, 6).T
        ok = np.array_equal(J, data.J)
        for pointer, frame in zip((P.ee_pose[0], P.ee_pose[1], P.torso_pose, P.base_pose), self.frames, strict=True):
            raw = np.ctypeslib.as_array(pointer, shape=(12,))
            pose = data.oMf[frame]
            ok = ok and np.array_equal(raw[:9].reshape(3, 3).T, pose.rotation) and np.array_equal(raw[9:], pose.translation)
        if not ok or not math.isfinite(float(J.sum())):
            raise RuntimeError("Pinocchio's Jacobians or placements are not where the C assembly reads them")

    def assemble(
        self,
        q: np.ndarray,
        target_positions: np.ndarray,
        target_rotations: np.ndarray,
        feedforward: bool,
        restart: bool,
        previous_velocity: np.ndarray | None,
    ) -> None:
        """Fill the bound `WholeBodyIK`'s QP buffers for this cycle (after its `forward(q)`)."""
        self.q[:] = q
        self.target_positions[:] = target_positions
        self.target_rotations[:] = target_rotations
        if previous_velocity is not None:
            self.previous_velocity[:] = previous_velocity
        self._assemble(self._ref, feedforward, restart, previous_velocity is not None)

    def finish(self, x: np.ndarray, tol: float) -> int:
        """Check daqp's solution ``x`` against the bounds now in the buffers: 0 usable (its
        velocities clipped into the bounds and divided by dt are in `velocity`), 1 not finite,
        2 outside a bound by more than ``tol``."""
        self.x[:] = x
        return int(self._finish(self._ref, tol))


class _Targets(ctypes.Structure):
    _fields_ = [
        ("ee_pose", _P * 2), ("input_p", _P), ("input_R", _P), ("wrench", _P),
        ("filter_p", _P * 2), ("filter_R", _P * 2), ("wrench_filter", _P * 2), ("offset", _P * 2),
        ("decay", _P * 2), ("gain", _P * 2), ("desired", _P * 2),
        ("beta", ctypes.c_double), ("wrench_beta", ctypes.c_double), ("max_translation", ctypes.c_double),
        ("max_rotation", ctypes.c_double), ("admittance", ctypes.c_long),
        ("out_p", _P), ("out_R", _P),
    ]  # fmt: skip


class NativeTargetChain:
    """The cycle's target chain in C, per arm: `lowpass.PoseLowPass.update`, the optional wrench
    filter (`lowpass.VectorLowPass.update`), `admittance.Admittance.update` and
    `Admittance.apply` (those Python methods are the reference; module doc). It updates the
    filters' and admittances' own state arrays in place, so their ``reset`` and every reader of
    their state stay as they are; it assumes the filters are initialized (`ready`).

    Bound to: the two filters, wrench filters (or None), admittances; the Pinocchio data and
    end-effector frames (the measured tool rotations, after the IK's forward pass); the sampled
    targets (2, 3) / (2, 3, 3) and the wrenches (2, 6) it reads; the commanded targets (2, 3) /
    (2, 3, 3) it writes. None of these arrays may be replaced afterwards."""

    def __init__(
        self,
        filters: Sequence[PoseLowPass],
        wrench_filters: Sequence[VectorLowPass] | None,
        admittances: Sequence[Admittance],
        data: pin.Data,
        ee_frames: tuple[int, int],
        sampled_positions: np.ndarray,
        sampled_rotations: np.ndarray,
        wrenches: np.ndarray,
        target_positions: np.ndarray,
        target_rotations: np.ndarray,
    ) -> None:
        lib = _required_library("target chain")
        self._run = lib.mof_targets_run
        self.filters, self.wrench_filters = list(filters), None if wrench_filters is None else list(wrench_filters)
        self._keep: list[object] = [data, self.filters, self.wrench_filters]
        shapes = {"sampled_positions": (sampled_positions, (2, 3)), "sampled_rotations": (sampled_rotations, (2, 3, 3)),
                  "wrenches": (wrenches, (2, 6)), "target_positions": (target_positions, (2, 3)),
                  "target_rotations": (target_rotations, (2, 3, 3))}  # fmt: skip
        for name, (array, shape) in shapes.items():
            _check_buffer(name, array, shape)
        T = _Targets()
        poses = [data.oMf[f] for f in ee_frames]
        self._keep.append(poses)
        for k in range(2):
            T.ee_pose[k] = _pointer(poses[k].rotation)
            filt, adm = filters[k], admittances[k]
            _check_buffer("filter position", filt.position, (3,))
            _check_buffer("filter rotation", filt.rotation, (3, 3))
            _check_buffer("admittance offset", adm.offset, (6,))
            T.filter_p[k], T.filter_R[k], T.offset[k] = _pointer(filt.position), _pointer(filt.rotation), _pointer(adm.offset)
            if wrench_filters is not None:
                _check_buffer("wrench filter", wrench_filters[k].value, (6,))
                T.wrench_filter[k] = _pointer(wrench_filters[k].value)
            for name, value in (("decay", adm._decay), ("gain", adm._gain), ("desired", adm._desired)):
                held = np.array(value, dtype=np.float64)
                _check_buffer(f"admittance {name}", held, (6,))
                self._keep.append(held)
                getattr(T, name)[k] = _pointer(held)
        betas = {f.beta for f in filters}
        config = admittances[0].config
        if len(betas) != 1 or any(a.config != config for a in admittances):
            raise ValueError("both arms' filters and admittances must share one configuration")
        T.beta = betas.pop()
        T.wrench_beta = wrench_filters[0].beta if wrench_filters is not None else 0.0
        T.max_translation, T.max_rotation = config.max_offset_translation_m, config.max_offset_rotation_rad
        T.admittance = int(config.enabled)
        T.input_p, T.input_R, T.wrench = _pointer(sampled_positions), _pointer(sampled_rotations), _pointer(wrenches)
        T.out_p, T.out_R = _pointer(target_positions), _pointer(target_rotations)
        self._keep += [sampled_positions, sampled_rotations, wrenches, target_positions, target_rotations]
        self._targets = T
        self._address = ctypes.addressof(T)
        self._values: np.ndarray | None = None
        self._values_address = 0

    def ready(self) -> bool:
        """Whether every filter it updates has a state (`run` assumes so)."""
        return all(f.initialized for f in self.filters) and (
            self.wrench_filters is None or all(f.initialized for f in self.wrench_filters)
        )

    def run(self) -> None:
        """One cycle of the chain for both arms (after the IK's forward pass and the sample)."""
        self._run(self._address, None, None, None, None, 0, 0.0, None)

    def run_sampled(self, queue: TargetQueue, now: float, values: np.ndarray) -> None:
        """`scheduler.TargetQueue.sample` at ``now`` into ``values`` (its (VALUES,) row, whose first
        six entries must be the sampled positions this chain reads) and the sampled rotations,
        then `run`, in one call. LookupError from an empty queue, as `sample`."""
        segment, fraction = queue.segment(now)
        addresses = queue.addresses()
        if self._values is not values:
            _check_buffer("values", values, (VALUES,))
            if values.ctypes.data != ctypes.cast(self._targets.input_p, ctypes.c_void_p).value:
                raise ValueError("values must begin with the sampled positions the chain reads")
            self._values, self._values_address = values, values.ctypes.data
        self._run(self._address, *addresses, segment, fraction, self._values_address)


def _check_buffer(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if array.shape != shape or array.dtype != np.float64 or not array.flags["C_CONTIGUOUS"]:
        raise ValueError(f"{name}: expected a contiguous float64 array of shape {shape}, got {array.dtype} {array.shape}")


def exp3(rotation_vector: np.ndarray) -> np.ndarray:
    """The C Exp of a rotation vector (3×3), for the tests (`pin.exp3` is the reference)."""
    w = np.ascontiguousarray(rotation_vector, dtype=np.float64)
    if w.shape != (3,):
        raise ValueError(f"expected a rotation vector (3,), got {w.shape}")
    lib = _required_library("cycle")
    R = np.zeros((3, 3))
    lib.mof_exp3(w.ctypes.data, R.ctypes.data)
    return R
