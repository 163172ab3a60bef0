"""Batched "skinny" linear layer for inference: Y_e = X_e W_eᵀ + b_e with few rows in X.

A frame expert at inference sees one observation window: its layers multiply a weight matrix
W_e ∈ ℝ^{O×K} by only N = B·T' ≤ 32 input vectors, so the cost is reading W (memory bound:
69 M fp32 weights per expert and step in the paper config). A general GEMM packs W into panels
first, which reads and writes it again; this kernel streams each W row once: 4 rows of W
against 4 input vectors at a time in 16 AVX-512 accumulators (on a CPU with AVX2 but not
AVX-512, e.g. an AMD Zen 3, whose 16 vector registers cannot hold that block, as two 2 × 4
blocks of 8-lane accumulators: `simd_level`), every expert and row block one OpenMP task
(torch's own OpenMP runtime, so no second thread pool competes for the cores).
The sum order differs from MKL's, so results agree to float round-off (tests: 1e-4).

bf16 weights (the bf16 inference path) go through a second kernel of the same shape, built from
its own source: each bf16 W row is streamed (half the bytes) and widened to fp32 in registers,
X stays fp32, so every product is exact and accumulates in fp32 (which shapes it takes depends on
whether the CPU has bf16 arithmetic: `bf16_kernel_limits`). The widening is two unpacks
against zero per 64-byte load, which leave the elements in an interleaved order; X is permuted
to that order once per call instead (1-thread paper config, the kernel's products of a chunk
interleaved with the shift-based widening in one process: 0.97× the time, median of 5 runs; the
AVX2 branch widens 8 at a time by the shift and reads X in its own order). Outside the size range
``torch.baddbmm`` in bf16 runs instead (X rounded to bf16; `kernel_available_bf16()`).

The C source is compiled on first use with the system C compiler (``cc -O3 -march=native
-fopenmp``) into ``$MOF_KERNEL_CACHE`` (default ``~/.cache/mof/kernels``), keyed by a hash of
source, flags, compiler and CPU (`kernel_cache_key`: ``-march=native`` builds for the CPU it
runs on, so a home shared between machines must not hand one CPU's binary to another, where it
can die with an illegal instruction). Without a compiler, without AVX-512F or AVX2 + FMA, with autograd on, off the CPU,
or outside N ≤ `MAX_ROWS`, K ≥ `MIN_REDUCTION`, `batched_linear` uses ``torch.baddbmm`` instead (same math);
`kernel_available()` says which one runs.

A stacked Conv1d (`batched_conv1d`) is the same product of its im2col rows; where a kernel runs
it, the kernel builds those rows from the unpadded input itself (one C routine in both sources).
"""

from __future__ import annotations

import ctypes
import string
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F

from mof_core import native
from mof_core.native import cpu_flags as cpu_flags  # re-exported: the kernels' CPU checks
from mof_core.native import cpu_identity as cpu_identity

#: the kernel runs for at most this many input rows and at least this reduction length: measured
#: on the 2-core CI CPU (1 thread), it reads W at ~2× MKL's rate for N ≤ 8, K ≥ 1024 (e.g. E=4,
#: N=4, O=1024, K=5120: 4.8 ms vs 11.1 ms), is even at N = 16, and loses for N = 32 or K ≤ 256.
MAX_ROWS = 16
MIN_REDUCTION = 512
#: the bf16-weight kernel's row limit on a CPU with bf16 arithmetic (AVX512_BF16 / AMX, where
#: oneDNN's bf16 products are native): the kernel widens each W vector once per 4 input rows, so
#: for 16 rows torch's bf16 product is faster there (1 thread, E=4, N=16, O=256, K=1280: 0.27 vs
#: 0.49 ms), for 8 rows even (0.23 ms each at K=1280), and for 4 rows 2× slower (O=1024, K=5120:
#: 4.2 vs 2.0 ms). Below MIN_REDUCTION torch's product runs there too.
MAX_ROWS_BF16 = 8
#: … and on a CPU without it (an Ice Lake: AVX-512F but no BF16), where torch's bf16 product is
#: emulated: the kernel was faster at every shape of a paper-config chunk (1 thread, E=4: N=16,
#: O=256, K=1280 0.50 vs 1.60 ms; N=16, O=14336, K=570 19 vs 41 ms; N=8, O=1024, K=256 0.27 vs
#: 0.73 ms; N=16, O=20, K=256 0.02 vs 0.11 ms), so it takes every product of up to 16 rows.
MAX_ROWS_BF16_EMULATED = 16
MIN_REDUCTION_BF16_EMULATED = 1

#: the im2col row builder both kernels' convolutions use (C, included in both sources)
_IM2COL_SOURCE = r"""
/* row t of the im2col of one channels-last sequence xs (T, C): row[c·κ + j] = xs[t·s − p + j, c]
   (C-major, as a (O, C, κ) weight flattens), zero where t·s − p + j leaves [0, T) */
static void im2col_row(const float* xs, long T, long C, long kernel, long stride, long padding, long t, float* row) {
    for (long j = 0; j < kernel; j++) {
        long ti = t * stride - padding + j;
        if (ti < 0 || ti >= T) { for (long c = 0; c < C; c++) row[c * kernel + j] = 0.0f; }
        else { const float* src = xs + ti * C; for (long c = 0; c < C; c++) row[c * kernel + j] = src[c]; }
    }
}
"""

#: which branch a built library holds (C, in every kernel source: this module's two and
#: fused_norm's): its vector width in floats
LANES_SOURCE = r"""
#if defined(__AVX512F__)
int mof_kernel_lanes(void) { return 16; }
#else
int mof_kernel_lanes(void) { return 8; }
#endif
"""

#: both sources' AVX2 blocks (C, `string.Template`): $suffix names them ("" or "_bf16"), $wtype
#: is W's element type, $load reads 8 of W as fp32 and $scalar widens one (empty for fp32)
_AVX2_BLOCKS = string.Template(r"""
static inline float hsum256(__m256 v) {
    __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}

/* AVX2 has 16 vector registers, so a 4×4 block of accumulators (16) and its operands would
   spill: the 4 rows of w go as two 2×4 blocks (8 accumulators, 2 w and 1 x vector live), each
   w row still read (and, for bf16, widened) once per 4 rows of x; x, a few KiB, is read twice
   from cache, in its own order. The K mod 8 tail is scalar. */
static inline void block2x4$suffix(const $wtype* w, const float* x, long K, int ro, int rn, float* out) {
    __m256 acc[2][4];
    for (int i = 0; i < 2; i++) for (int j = 0; j < 4; j++) acc[i][j] = _mm256_setzero_ps();
    long k = 0;
    for (; k + 8 <= K; k += 8) {
        __m256 w0 = $load(w + k), w1 = ro > 1 ? $load(w + K + k) : _mm256_setzero_ps();
        for (int j = 0; j < 4; j++) {
            __m256 xv = j < rn ? _mm256_loadu_ps(x + j * K + k) : _mm256_setzero_ps();
            acc[0][j] = _mm256_fmadd_ps(w0, xv, acc[0][j]);
            acc[1][j] = _mm256_fmadd_ps(w1, xv, acc[1][j]);
        }
    }
    for (int i = 0; i < ro; i++)
        for (int j = 0; j < rn; j++) {
            float t = 0.0f;
            for (long kk = k; kk < K; kk++) t += $scalar(w[i * K + kk]) * x[j * K + kk];
            out[i * 4 + j] = hsum256(acc[i][j]) + t;
        }
}

/* out[i*4 + j] = <w row i, x row j> for ro <= 4 rows of w and rn <= 4 rows of x (length K). */
static inline void block4x4$suffix(const $wtype* w, const float* x, long K, int ro, int rn, float* out) {
    block2x4$suffix(w, x, K, ro < 2 ? ro : 2, rn, out);
    if (ro > 2) block2x4$suffix(w + 2 * K, x, K, ro - 2, rn, out + 8);
}
""")


def _avx2_blocks(suffix: str, wtype: str, load: str, scalar: str) -> str:
    """`_AVX2_BLOCKS` for one source: the fp32 one, or the bf16-weight one."""
    return _AVX2_BLOCKS.substitute(suffix=suffix, wtype=wtype, load=load, scalar=scalar)


_SOURCE = r"""
#include <immintrin.h>
#include <stddef.h>
#include <stdlib.h>
""" + LANES_SOURCE + _IM2COL_SOURCE + r"""

#if defined(__AVX512F__)
/* out[i*4 + j] = <w row i, x row j> for ro <= 4 rows of w and rn <= 4 rows of x (length K). */
static inline void block4x4(const float* w, const float* x, long K, int ro, int rn, float* out) {
    __m512 acc[4][4];
    for (int i = 0; i < 4; i++) for (int j = 0; j < 4; j++) acc[i][j] = _mm512_setzero_ps();
    long k = 0;
    for (; k + 16 <= K; k += 16) {
        __m512 xv[4], wv[4];
        for (int j = 0; j < 4; j++) xv[j] = j < rn ? _mm512_loadu_ps(x + j * K + k) : _mm512_setzero_ps();
        for (int i = 0; i < 4; i++) wv[i] = i < ro ? _mm512_loadu_ps(w + i * K + k) : _mm512_setzero_ps();
        for (int i = 0; i < 4; i++) for (int j = 0; j < 4; j++) acc[i][j] = _mm512_fmadd_ps(wv[i], xv[j], acc[i][j]);
    }
    if (k < K) {
        __mmask16 m = (__mmask16)((1u << (K - k)) - 1u);
        __m512 xv[4], wv[4];
        for (int j = 0; j < 4; j++) xv[j] = j < rn ? _mm512_maskz_loadu_ps(m, x + j * K + k) : _mm512_setzero_ps();
        for (int i = 0; i < 4; i++) wv[i] = i < ro ? _mm512_maskz_loadu_ps(m, w + i * K + k) : _mm512_setzero_ps();
        for (int i = 0; i < 4; i++) for (int j = 0; j < 4; j++) acc[i][j] = _mm512_fmadd_ps(wv[i], xv[j], acc[i][j]);
    }
    for (int i = 0; i < ro; i++) for (int j = 0; j < rn; j++) out[i * 4 + j] = _mm512_reduce_add_ps(acc[i][j]);
}
#elif defined(__AVX2__) && defined(__FMA__)
""" + _avx2_blocks("", "float", "_mm256_loadu_ps", "") + r"""
#else
#error "the kernel needs AVX-512F, or AVX2 with FMA"
#endif

/* Y[e, n, o] = bias[e, o] + sum_k X[e, n, k] W[e, o, k];  all contiguous, bias may be NULL. */
static void products(const float* X, const float* W, const float* bias, float* Y,
                     long E, long N, long O, long K, int nthreads) {
    long ob = (O + 3) / 4;
    #pragma omp parallel for collapse(2) schedule(dynamic, 8) num_threads(nthreads)
    for (long e = 0; e < E; e++) {
        for (long b = 0; b < ob; b++) {
            long o0 = b * 4;
            int ro = (int)(O - o0 < 4 ? O - o0 : 4);
            const float* w = W + (e * O + o0) * K;
            for (long n0 = 0; n0 < N; n0 += 4) {
                int rn = (int)(N - n0 < 4 ? N - n0 : 4);
                float out[16];
                block4x4(w, X + (e * N + n0) * K, K, ro, rn, out);
                for (int j = 0; j < rn; j++) {
                    float* y = Y + (e * N + n0 + j) * O + o0;
                    for (int i = 0; i < ro; i++) y[i] = out[i * 4 + j] + (bias ? bias[e * O + o0 + i] : 0.0f);
                }
            }
        }
    }
}
int mof_batched_linear(const float* X, const float* W, const float* bias, float* Y,
                       long E, long N, long O, long K, int nthreads) {
    products(X, W, bias, Y, E, N, O, K, nthreads);
    return 0;
}

/* Conv1d of X (E, B, T, C) fp32, channels last: the products of its im2col rows (`im2col_row`,
   built here instead of torch's pad, unfold and reshape copy) with W (E, O, C·κ); Y (E, B·T', O) */
int mof_batched_conv1d(const float* X, const float* W, const float* bias, float* Y,
                       long E, long B, long T, long C, long kernel, long stride, long padding,
                       long O, int nthreads) {
    long To = (T + 2 * padding - kernel) / stride + 1, K = C * kernel, N = B * To;
    float* rows = (float*)malloc(sizeof(float) * (size_t)(E * N * K));
    if (!rows) return 1;
    for (long eb = 0; eb < E * B; eb++)
        for (long t = 0; t < To; t++) im2col_row(X + eb * T * C, T, C, kernel, stride, padding, t, rows + (eb * To + t) * K);
    products(rows, W, bias, Y, E, N, O, K, nthreads);
    free(rows);
    return 0;
}
"""

#: the bf16 variant (bf16 weights, fp32 inputs, accumulation and output): each W row is half the
#: bytes to stream, and it is widened to fp32 in registers (bf16 is the top half of an fp32: a
#: zero-extend and a 16-bit shift) for fp32 FMAs. This beats AVX-512 BF16's ``vdpbf16ps`` on the
#: CI CPU: that instruction ran at 1.6 G/s against 6.4 G/s for the 512-bit FMA (32 vs 16
#: products each), so the dot-product kernel was compute-bound for N ≥ 4 (measured 1 thread, E=4,
#: N=4, O=2048, K=10240: 13.5 → 12.2 ms); and X needs no rounding to bf16, so each product is
#: exact (the weight's bf16 value times the fp32 input). AVX-512F (or AVX2 + FMA) only: no BF16
#: extension needed.
_SOURCE_BF16 = r"""
#include <immintrin.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
""" + LANES_SOURCE + _IM2COL_SOURCE + r"""

static inline float bf16_to_float(uint16_t v) { uint32_t u = (uint32_t)v << 16; float f; memcpy(&f, &u, 4); return f; }
#if defined(__AVX512F__)
/* 16 bf16 → 16 fp32: the bf16 bits are the upper half of the fp32 ones */
static inline __m512 widen16(__m256i v) { return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(v), 16)); }

/* out[i*4 + j] = <w row i (bf16), x row j (fp32)> for ro <= 4 rows of w and rn <= 4 rows of x.
   Each full 32-element chunk of a W row is one 64-byte load widened by two unpacks against zero
   (the bf16 bits land in the upper half of each 32-bit lane, in the order
   0-3 8-11 16-19 24-27 | 4-7 12-15 20-23 28-31); xp holds X permuted to that order chunk by chunk
   (`permute_row`), so the sums are the same products. The last K mod 32 elements are in X's order. */
static inline void block4x4_bf16(const uint16_t* w, const float* xp, long K, int ro, int rn, float* out) {
    __m512 acc[4][4];
    const __m512i zero = _mm512_setzero_si512();
    for (int i = 0; i < 4; i++) for (int j = 0; j < 4; j++) acc[i][j] = _mm512_setzero_ps();
    long k = 0;
    for (; k + 32 <= K; k += 32) {
        __m512 xlo[4], xhi[4];
        for (int j = 0; j < 4; j++) {
            xlo[j] = j < rn ? _mm512_loadu_ps(xp + j * K + k) : _mm512_setzero_ps();
            xhi[j] = j < rn ? _mm512_loadu_ps(xp + j * K + k + 16) : _mm512_setzero_ps();
        }
        for (int i = 0; i < 4; i++) {
            __m512i v = i < ro ? _mm512_loadu_si512((const void*)(w + i * K + k)) : zero;
            __m512 lo = _mm512_castsi512_ps(_mm512_unpacklo_epi16(zero, v));
            __m512 hi = _mm512_castsi512_ps(_mm512_unpackhi_epi16(zero, v));
            for (int j = 0; j < 4; j++) acc[i][j] = _mm512_fmadd_ps(hi, xhi[j], _mm512_fmadd_ps(lo, xlo[j], acc[i][j]));
        }
    }
    for (; k + 16 <= K; k += 16) {
        __m512 xv[4], wv[4];
        for (int j = 0; j < 4; j++) xv[j] = j < rn ? _mm512_loadu_ps(xp + j * K + k) : _mm512_setzero_ps();
        for (int i = 0; i < 4; i++) wv[i] = i < ro ? widen16(_mm256_loadu_si256((const __m256i*)(w + i * K + k))) : _mm512_setzero_ps();
        for (int i = 0; i < 4; i++) for (int j = 0; j < 4; j++) acc[i][j] = _mm512_fmadd_ps(wv[i], xv[j], acc[i][j]);
    }
    if (k < K) {
        __mmask16 m = (__mmask16)((1u << (K - k)) - 1u);
        __m512 xv[4], wv[4];
        for (int j = 0; j < 4; j++) xv[j] = j < rn ? _mm512_maskz_loadu_ps(m, xp + j * K + k) : _mm512_setzero_ps();
        for (int i = 0; i < 4; i++) wv[i] = i < ro ? widen16(_mm256_maskz_loadu_epi16(m, w + i * K + k)) : _mm512_setzero_ps();
        for (int i = 0; i < 4; i++) for (int j = 0; j < 4; j++) acc[i][j] = _mm512_fmadd_ps(wv[i], xv[j], acc[i][j]);
    }
    for (int i = 0; i < ro; i++) for (int j = 0; j < rn; j++) out[i * 4 + j] = _mm512_reduce_add_ps(acc[i][j]);
}

/* one row (length K) of X into the chunk order block4x4_bf16 reads (two two-source permutes per
   32 elements); the tail (K mod 32) is copied */
static void permute_row(const float* s, float* d, long K) {
    /* source index of each output lane: lo takes 0-3 8-11 16-19 24-27, hi 4-7 12-15 20-23 28-31
       (indices ≥ 16 select from the second register, elements 16-31) */
    const __m512i lo_idx = _mm512_setr_epi32(0, 1, 2, 3, 8, 9, 10, 11, 16, 17, 18, 19, 24, 25, 26, 27);
    const __m512i hi_idx = _mm512_setr_epi32(4, 5, 6, 7, 12, 13, 14, 15, 20, 21, 22, 23, 28, 29, 30, 31);
    long k = 0;
    for (; k + 32 <= K; k += 32) {
        __m512 a = _mm512_loadu_ps(s + k), b = _mm512_loadu_ps(s + k + 16);
        _mm512_storeu_ps(d + k, _mm512_permutex2var_ps(a, lo_idx, b));
        _mm512_storeu_ps(d + k + 16, _mm512_permutex2var_ps(a, hi_idx, b));
    }
    for (; k < K; k++) d[k] = s[k];
}
#elif defined(__AVX2__) && defined(__FMA__)
/* 8 bf16 → 8 fp32 (zero-extend, shift into the upper half) */
static inline __m256 widen8(const uint16_t* p) {
    return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(_mm_loadu_si128((const __m128i*)p)), 16));
}

""" + _avx2_blocks("_bf16", "uint16_t", "widen8", "bf16_to_float") + r"""

/* the AVX2 block reads x in its own order: a copy */
static void permute_row(const float* s, float* d, long K) { memcpy(d, s, sizeof(float) * (size_t)K); }
#else
#error "the kernel needs AVX-512F, or AVX2 with FMA"
#endif

/* Y[e, n, o] = bias[e, o] + sum_k xp[e, n, k] W[e, o, k], xp in the permuted order */
static void products_bf16(const float* xp, const uint16_t* W, const uint16_t* bias, float* Y,
                          long E, long N, long O, long K, int nthreads) {
    long ob = (O + 3) / 4;
    #pragma omp parallel for collapse(2) schedule(dynamic, 8) num_threads(nthreads)
    for (long e = 0; e < E; e++) {
        for (long b = 0; b < ob; b++) {
            long o0 = b * 4;
            int ro = (int)(O - o0 < 4 ? O - o0 : 4);
            const uint16_t* w = W + (e * O + o0) * K;
            for (long n0 = 0; n0 < N; n0 += 4) {
                int rn = (int)(N - n0 < 4 ? N - n0 : 4);
                float out[16];
                block4x4_bf16(w, xp + (e * N + n0) * K, K, ro, rn, out);
                for (int j = 0; j < rn; j++) {
                    float* y = Y + (e * N + n0 + j) * O + o0;
                    for (int i = 0; i < ro; i++) y[i] = out[i * 4 + j] + (bias ? bf16_to_float(bias[e * O + o0 + i]) : 0.0f);
                }
            }
        }
    }
}

int mof_batched_linear_bf16(const float* X, const uint16_t* W, const uint16_t* bias, float* Y,
                            long E, long N, long O, long K, int nthreads) {
    float* xp = (float*)malloc(sizeof(float) * (size_t)(E * N * K));
    if (!xp) return 1;
    for (long r = 0; r < E * N; r++) permute_row(X + r * K, xp + r * K, K);
    products_bf16(xp, W, bias, Y, E, N, O, K, nthreads);
    free(xp);
    return 0;
}

/* Conv1d of X (E, B, T, C) fp32, channels last, as the product of its im2col rows
   (`im2col_row`) with W (E, O, C·κ), each row built here and permuted into the order the
   products read, instead of torch's pad, unfold and reshape copy. Y (E, B·T', O),
   T' = (T + 2p − κ) / s + 1. */
int mof_batched_conv1d_bf16(const float* X, const uint16_t* W, const uint16_t* bias, float* Y,
                            long E, long B, long T, long C, long kernel, long stride, long padding,
                            long O, int nthreads) {
    long To = (T + 2 * padding - kernel) / stride + 1, K = C * kernel, N = B * To;
    float* xp = (float*)malloc(sizeof(float) * (size_t)(E * N * K));
    float* row = (float*)malloc(sizeof(float) * (size_t)K);
    if (!xp || !row) { free(xp); free(row); return 1; }
    for (long eb = 0; eb < E * B; eb++) {
        for (long t = 0; t < To; t++) {
            im2col_row(X + eb * T * C, T, C, kernel, stride, padding, t, row);
            permute_row(row, xp + (eb * To + t) * K, K);
        }
    }
    free(row);
    products_bf16(xp, W, bias, Y, E, N, O, K, nthreads);
    free(xp);
    return 0;
}
"""

_FLAGS = ["-O3", "-march=native", "-fopenmp", "-shared", "-fPIC"]


def simd_level(cpuinfo: str | None = None) -> str | None:
    """Which branch of the kernels' C source ``-march=native`` compiles here: "avx512"
    (AVX-512F), "avx2" (AVX2 with FMA: e.g. AMD Zen 2-3, Intel before Skylake-X), or None (the
    kernels cannot run; torch runs instead). ``cpuinfo`` as in `cpu_flags`."""
    flags = cpu_flags(cpuinfo)
    if "avx512f" in flags:
        return "avx512"
    if {"avx2", "fma"} <= flags:
        return "avx2"
    return None


def native_bf16(cpuinfo: str | None = None) -> bool:
    """Whether the CPU computes in bf16 itself (AVX512_BF16 or AMX-BF16), so that torch's bf16
    products and convolutions (oneDNN) are native; without it they are emulated, and slower
    than fp32 for the ResNet trunks (`mof_core.policy.mof.MoFPolicy.set_inference_dtype`)."""
    return bool({"avx512_bf16", "amx_bf16"} & cpu_flags(cpuinfo))


_NATIVE_BF16: bool | None = None


def bf16_kernel_limits() -> tuple[int, int]:
    """(most input rows, least reduction length) for which the bf16-weight kernel runs instead of
    torch's bf16 product: `MAX_ROWS_BF16`, `MIN_REDUCTION` with native bf16 (`native_bf16`),
    `MAX_ROWS_BF16_EMULATED`, `MIN_REDUCTION_BF16_EMULATED` without (the CPU is read once)."""
    global _NATIVE_BF16
    if _NATIVE_BF16 is None:
        _NATIVE_BF16 = native_bf16()
    if _NATIVE_BF16:
        return MAX_ROWS_BF16, MIN_REDUCTION
    return MAX_ROWS_BF16_EMULATED, MIN_REDUCTION_BF16_EMULATED


def kernel_cache_key(source: str, compiler_version: str, cpu: str | None = None, extra_flags: Sequence[str] = ()) -> str:
    """The compiled kernel's cache key (`mof_core.native.cache_key`) for `_FLAGS` and
    ``extra_flags``: a hash of the source, the flags, the compiler's ``--version`` and the CPU."""
    return native.cache_key(source, [*_FLAGS, *extra_flags], compiler_version, cpu)


#: the linear kernels' C signature: X, W, bias, Y, then E, N, O, K, then the thread count
_LINEAR_ARGTYPES = [ctypes.c_void_p] * 4 + [ctypes.c_long] * 4 + [ctypes.c_int]


#: the convolution kernels' (fp32 and bf16): X, W, bias, Y, then E, B, T, C, kernel, stride, padding, O, then the thread count
_CONV_ARGTYPES = [ctypes.c_void_p] * 4 + [ctypes.c_long] * 8 + [ctypes.c_int]


def _build(source: str = _SOURCE, symbol: str = "mof_batched_linear", argtypes: Sequence[type] | None = None,
           more: Mapping[str, Sequence[type]] | None = None, extra_flags: Sequence[str] = ()) -> ctypes.CDLL:
    """Compile `source` (C, an AVX-512 and an AVX2 branch: `simd_level`) into the kernel cache
    unless it is there (`mof_core.native.build`), load it and type `symbol` (``argtypes``,
    default the linear kernels' signature; an int result) and the other symbols of `more`
    (name → argtypes). Raises RuntimeError without a compiler or either instruction set, or
    when the compilation fails. ``extra_flags`` follow ``-march=native`` (``-mno-avx512f``
    compiles the AVX2 branch on an AVX-512 CPU: how the tests check both branches on one machine)."""
    if simd_level() is None:
        raise RuntimeError("the CPU has neither AVX-512F nor AVX2 with FMA")
    symbols = {symbol: _LINEAR_ARGTYPES if argtypes is None else argtypes, **(more or {})}
    return native.build(source, symbol, [*_FLAGS, *extra_flags], {n: (t, ctypes.c_int) for n, t in symbols.items()})


class LazyKernel(native.LazyLibrary):
    """A C kernel built (`_build`) and loaded on first use, once per process (thread-safe).
    ``MOF_DISABLE_KERNEL`` or a failed build leaves it unavailable, with the reason kept: callers
    then run their torch path. ``argtypes`` default to the linear kernels' signature; `more`
    types further symbols of the same source."""

    def __init__(self, source: str, symbol: str, label: str, argtypes: Sequence[type] | None = None,
                 more: Mapping[str, Sequence[type]] | None = None) -> None:
        super().__init__(lambda: _build(source, symbol, argtypes, more))
        self.source, self.symbol, self.label, self.argtypes, self.more = source, symbol, label, argtypes, more

    def available(self) -> tuple[bool, str]:
        """(True, its label after the instruction set, e.g. "avx2 kernel") or (False, why not)."""
        return (True, f"{simd_level()} {self.label}") if self.library() is not None else (False, self.error or "unknown")


_LINEAR = LazyKernel(_SOURCE, "mof_batched_linear", "kernel", more={"mof_batched_conv1d": _CONV_ARGTYPES})
_LINEAR_BF16 = LazyKernel(_SOURCE_BF16, "mof_batched_linear_bf16", "bf16-weight kernel",
                          more={"mof_batched_conv1d_bf16": _CONV_ARGTYPES})


def kernel_available_bf16() -> tuple[bool, str]:
    """(True, e.g. "avx512 bf16-weight kernel") or (False, why not): what `batched_linear` runs for bf16 weights."""
    return _LINEAR_BF16.available()


def kernel_available() -> tuple[bool, str]:
    """(True, e.g. "avx2 kernel") or (False, why not): what `batched_linear` runs without autograd."""
    return _LINEAR.available()


def batched_linear_torch(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """Reference: Y_e = X_e W_eᵀ + b_e; x (E, N, K), weight (E, O, K), bias (E, O)."""
    if bias is None:
        return torch.bmm(x, weight.transpose(1, 2))
    return torch.baddbmm(bias[:, None, :], x, weight.transpose(1, 2))


def _fp32_kernel_applies(n: int, k: int, x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether the fp32 kernel takes a product of n rows and reduction length k."""
    return (n <= MAX_ROWS and k >= MIN_REDUCTION and x.device.type == "cpu" and x.dtype == torch.float32
            and weight.dtype == torch.float32 and not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad)))


def _bf16_kernel_applies(n: int, k: int, x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether the bf16-weight kernel takes a product of n rows and reduction length k."""
    max_rows, min_reduction = bf16_kernel_limits()
    return (n <= max_rows and k >= min_reduction and x.device.type == "cpu"
            and not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad)))


def batched_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """Y (E, N, O) = X (E, N, K) W (E, O, K)ᵀ + b (E, O), with the streaming kernel when it applies.

    bf16 weights (the bf16 inference path): the kernel multiplies each bf16 weight by the fp32
    input exactly and accumulates in fp32; Y is fp32 (the activations between layers stay fp32;
    only the weights are bf16). The torch fallback (`batched_linear_bf16_torch`) rounds X to
    bf16 first, as a bf16 matmul does."""
    e, n, k = x.shape
    if weight.shape[0] != e or weight.shape[2] != k or (bias is not None and bias.shape != weight.shape[:2]):
        raise ValueError(f"batched_linear: x {tuple(x.shape)}, weight {tuple(weight.shape)}, bias "
                         f"{None if bias is None else tuple(bias.shape)} do not fit")
    if weight.dtype == torch.bfloat16:
        return _batched_linear_bf16(x, weight, bias)
    lib = _LINEAR.library() if _fp32_kernel_applies(n, k, x, weight) else None
    if lib is None:
        return batched_linear_torch(x, weight, bias)
    x = x.contiguous()
    weight = weight.contiguous()
    if bias is not None:
        bias = bias.contiguous()
    y = torch.empty((e, n, weight.shape[1]), dtype=torch.float32)
    lib.mof_batched_linear(x.data_ptr(), weight.data_ptr(), 0 if bias is None else bias.data_ptr(), y.data_ptr(),
                           e, n, weight.shape[1], k, torch.get_num_threads())
    return y


def batched_linear_bf16_torch(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """The bf16 path without the kernel: bf16 X and W, product in torch (oneDNN), fp32 Y. It
    rounds X to bf16 (the kernel does not), so it agrees with the kernel to bf16 rounding."""
    xb = x.to(torch.bfloat16)
    if bias is None:
        return torch.bmm(xb, weight.transpose(1, 2)).to(torch.float32)
    return torch.baddbmm(bias.to(torch.bfloat16)[:, None, :], xb, weight.transpose(1, 2)).to(torch.float32)


def _batched_linear_bf16(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    e, n, k = x.shape
    lib = _LINEAR_BF16.library() if _bf16_kernel_applies(n, k, x, weight) else None
    if lib is None:
        return batched_linear_bf16_torch(x, weight, bias)
    xf = x.to(torch.float32).contiguous()
    weight = weight.contiguous()
    if bias is not None:
        bias = bias.to(torch.bfloat16).contiguous()
    y = torch.empty((e, n, weight.shape[1]), dtype=torch.float32)
    if lib.mof_batched_linear_bf16(xf.data_ptr(), weight.data_ptr(), 0 if bias is None else bias.data_ptr(), y.data_ptr(),
                                   e, n, weight.shape[1], k, torch.get_num_threads()) != 0:
        raise MemoryError(f"batched_linear (bf16 kernel): no memory for the permuted input ({e}×{n}×{k} fp32)")
    return y


def im2col(x: torch.Tensor, kernel: int, stride: int, padding: int) -> torch.Tensor:
    """The im2col rows of a channels-last Conv1d input: x (E, B, T, C) → (E, B·T', C·κ) with
    row (e, b, t) = [x_pad[e, b, t·s + j, c] at c·κ + j] (C-major, as a (O, C, κ) weight
    flattens), x_pad zero-padded by `padding` steps each side, T' = (T + 2p − κ) / s + 1."""
    e, b, t, c = x.shape
    if kernel == 1 and stride == 1 and padding == 0:
        return x.reshape(e, b * t, c)
    xp = F.pad(x, (0, 0, padding, padding)) if padding else x
    patches = xp.unfold(2, kernel, stride)  # (E, B, T', C, κ)
    return patches.reshape(e, b * patches.shape[2], c * kernel)


def batched_conv1d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                   kernel: int, stride: int, padding: int) -> torch.Tensor:
    """E stacked Conv1d of channels-last inputs: x (E, B, T, C), weight (E, O, C·κ), bias (E, O)
    → (E, B, T', O) = im2col(x) Wᵀ + b (`im2col`, `batched_linear`).

    Where `batched_linear` would run a kernel on the im2col rows (fp32 or bf16 weights, the rows
    are B·T'), the kernel builds the rows itself from the unpadded x (``mof_batched_conv1d``,
    ``mof_batched_conv1d_bf16``, each row straight into the order its products read). The
    products are the same, bit for bit; what is saved is torch's pad, unfold and copy per
    convolution (a paper-config bf16 chunk, 2 threads: 786 → 703 ms, docs/policy.md)."""
    e, b, t, c = x.shape
    t_out = (t + 2 * padding - kernel) // stride + 1
    if weight.shape[0] != e or weight.shape[2] != c * kernel or t_out < 1 or (bias is not None and bias.shape != weight.shape[:2]):
        raise ValueError(f"batched_conv1d: x {tuple(x.shape)}, weight {tuple(weight.shape)}, kernel {kernel}, "
                         f"stride {stride}, padding {padding} do not fit")
    n, k, o = b * t_out, c * kernel, weight.shape[1]
    fn = None
    if not (kernel == 1 and stride == 1 and padding == 0):  # 1×1: the rows are x itself (a view)
        if weight.dtype == torch.bfloat16 and _bf16_kernel_applies(n, k, x, weight):
            lib = _LINEAR_BF16.library()
            fn = None if lib is None else lib.mof_batched_conv1d_bf16
            if bias is not None:
                bias = bias.to(torch.bfloat16)
        elif weight.dtype == torch.float32 and _fp32_kernel_applies(n, k, x, weight):
            lib = _LINEAR.library()
            fn = None if lib is None else lib.mof_batched_conv1d
    if fn is None:
        return batched_linear(im2col(x, kernel, stride, padding), weight, bias).view(e, b, t_out, -1)
    xf = x.to(torch.float32).contiguous()
    weight = weight.contiguous()
    if bias is not None:
        bias = bias.contiguous()
    y = torch.empty((e, b, t_out, o), dtype=torch.float32)
    if fn(xf.data_ptr(), weight.data_ptr(), 0 if bias is None else bias.data_ptr(), y.data_ptr(),
          e, b, t, c, kernel, stride, padding, o, torch.get_num_threads()) != 0:
        raise MemoryError(f"batched_conv1d (kernel): no memory for the im2col rows ({e}×{n}×{k} fp32)")
    return y
