"""GroupNorm → Mish → FiLM of the stacked U-Net experts as one pass over the activations.

Every `Conv1dBlock` of Diffusion Policy's U-Net ends in y = Mish(GN(x)), and the first block of
each residual block is followed by FiLM, y ← s ⊙ y + b (or y + b without the scale). On the
stacked experts at inference (E experts, batch 1, horizon ≤ 16) these are small tensors, so the
four or five torch operators of each (`F.group_norm` on a permuted copy, the copy back to
channels-last, `F.mish`, `torch.addcmul`, plus the bf16 → fp32 cast of the affine parameters)
cost their per-operator overhead and thread hand-offs, not arithmetic: ~20 % of a paper-config
bf16 chunk on the 2-core CPU. Here one C function computes, for x ∈ ℝ^{E×B×T×C} (channels last)
with G groups of C/G channels, per (e, b, g)

    μ = mean over (t, c ∈ g) of x,   σ² = mean of (x − μ)²   (two passes, summed in float64),
    z = γ_{e,c} (x − μ) / √(σ² + ε) + β_{e,c},
    y = Mish(z) = z · tanh(softplus(z)) = z · n / (n + 2),  n = eᶻ (eᶻ + 2),
    y ← s_{e,b,c} y + b_{e,b,c}   (FiLM, optional; s ≡ 1 without the scale),

the (e, b, g) groups split over the threads. eᶻ is Cephes' single-precision exponential
(range reduction by ln 2 in two parts, a degree-5 polynomial, ``vscalefps``), relative error
~1e-7 (AVX2: 2ⁿ built in the exponent bits instead, the same values); for z ≥ 20, Mish(z) = z to
float precision and n would overflow, so z is returned. The
affine parameters may be fp32 or bf16 (the bf16 inference path stores them with the weights;
bf16 is the upper half of an fp32, widened in registers). The result agrees with the torch
operators to ~1e-6 (tests: `tests/core/test_fused_norm.py`).

Built like the linear kernels (`skinny_gemm.LazyKernel`: compiled on first use, cached by
source, compiler and CPU, an AVX-512 and an AVX2 branch). Without it (no compiler, neither
AVX-512F nor AVX2 with FMA, autograd on, off the CPU, not fp32) `group_norm_mish` runs the torch operators (`group_norm_mish_torch`, the reference).
"""

from __future__ import annotations

import ctypes
import string

import torch
import torch.nn.functional as F

from mof_core.models import skinny_gemm

#: the exponential's range reduction and polynomial, and Mish before its cut at 20, for one
#: vector width (C, `string.Template`: ${v} the intrinsics' prefix, ${vec} the vector type,
#: ${round} the round-to-nearest intrinsic, ${bits} the width in the names). The exponential's
#: body ends with p = e^r and n; each branch scales p by 2ⁿ its own way. ``mish_value`` is
#: z · n / (n + 2), n = eᶻ(eᶻ + 2); each branch blends in z past the cut its own way.
_EXP_BODY = string.Template(r"""
    /* Cephes expf: x = n ln2 + r (ln2 in two parts), e^r by a degree-5 polynomial, times 2^n */
    x = ${v}_min_ps(${v}_max_ps(x, ${v}_set1_ps(-87.0f)), ${v}_set1_ps(88.0f));
    ${vec} n = ${round}(${v}_mul_ps(x, ${v}_set1_ps(1.44269504088896341f)),
                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    ${vec} r = ${v}_fnmadd_ps(n, ${v}_set1_ps(0.693359375f), x);
    r = ${v}_fnmadd_ps(n, ${v}_set1_ps(-2.12194440e-4f), r);
    ${vec} p = ${v}_set1_ps(1.9875691500e-4f);
    p = ${v}_fmadd_ps(p, r, ${v}_set1_ps(1.3981999507e-3f));
    p = ${v}_fmadd_ps(p, r, ${v}_set1_ps(8.3334519073e-3f));
    p = ${v}_fmadd_ps(p, r, ${v}_set1_ps(4.1665795894e-2f));
    p = ${v}_fmadd_ps(p, r, ${v}_set1_ps(1.6666665459e-1f));
    p = ${v}_fmadd_ps(p, r, ${v}_set1_ps(5.0000001201e-1f));
    p = ${v}_fmadd_ps(p, ${v}_mul_ps(r, r), ${v}_add_ps(r, ${v}_set1_ps(1.0f)));""")
_MISH_VALUE = string.Template(r"""
static inline ${vec} mish_value${bits}(${vec} z) {
    ${vec} e = exp${bits}(${v}_min_ps(z, ${v}_set1_ps(20.0f)));
    ${vec} n = ${v}_mul_ps(e, ${v}_add_ps(e, ${v}_set1_ps(2.0f)));
    return ${v}_mul_ps(z, ${v}_div_ps(n, ${v}_add_ps(n, ${v}_set1_ps(2.0f))));
}""")

_SOURCE = r"""
#include <immintrin.h>
#include <math.h>
#include <stdint.h>
""" + skinny_gemm.LANES_SOURCE + r"""
#if defined(__AVX512F__)
static inline __m512 exp512(__m512 x) {
""" + _EXP_BODY.substitute(v="_mm512", vec="__m512", round="_mm512_roundscale_ps") + r"""
    return _mm512_scalef_ps(p, n);
}
""" + _MISH_VALUE.substitute(v="_mm512", vec="__m512", bits="512") + r"""

static inline __m512 mish512(__m512 z) {
    __m512 y = mish_value512(z);
    return _mm512_mask_blend_ps(_mm512_cmp_ps_mask(z, _mm512_set1_ps(20.0f), _CMP_GE_OQ), y, z);
}

static inline __m512 load_param(const void* p, long i, int bf16, __mmask16 m) {
    if (bf16) return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(
                         _mm256_maskz_loadu_epi16(m, (const uint16_t*)p + i)), 16));
    return _mm512_maskz_loadu_ps(m, (const float*)p + i);
}

/* y (E,B,T,C) = FiLM(Mish(GroupNorm(x))); gamma/beta (E*C) fp32 or bf16 (params_bf16);
   film: NULL or a table whose row for (e, b) starts at film + e*film_se + b*film_sb, the scale at
   [0, C) when film_scale (then the bias at [C, 2C)), else the bias at [0, C). */
int mof_group_norm_mish(const float* x, float* y, const void* gamma, const void* beta, int params_bf16,
                        const float* film, long film_se, long film_sb, int film_scale,
                        long E, long B, long T, long C, long G, float eps, int nthreads) {
    long cg = C / G;
    #pragma omp parallel for schedule(static) num_threads(nthreads)
    for (long idx = 0; idx < E * B * G; idx++) {
        long g = idx % G, eb = idx / G, e = eb / B, b = eb % B;
        const float* xs = x + eb * T * C + g * cg;
        float* ys = y + eb * T * C + g * cg;
        /* the statistics accumulate in double (8 lanes each for the low and high halves) */
        __m512d lo = _mm512_setzero_pd(), hi = _mm512_setzero_pd();
        for (long t = 0; t < T; t++)
            for (long j = 0; j < cg; j += 16) {
                __mmask16 m = cg - j >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << (cg - j)) - 1u);
                __m512 v = _mm512_maskz_loadu_ps(m, xs + t * C + j);
                lo = _mm512_add_pd(lo, _mm512_cvtps_pd(_mm512_castps512_ps256(v)));
                hi = _mm512_add_pd(hi, _mm512_cvtps_pd(_mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(v), 1))));
            }
        double count = (double)(T * cg);
        double mean = _mm512_reduce_add_pd(_mm512_add_pd(lo, hi)) / count;
        __m512d mud = _mm512_set1_pd(mean);
        lo = _mm512_setzero_pd(); hi = _mm512_setzero_pd();
        for (long t = 0; t < T; t++)
            for (long j = 0; j < cg; j += 16) {
                __mmask16 m = cg - j >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << (cg - j)) - 1u);
                __m512 v = _mm512_maskz_loadu_ps(m, xs + t * C + j);
                __m512d a = _mm512_maskz_sub_pd((__mmask8)(m & 0xFF), _mm512_cvtps_pd(_mm512_castps512_ps256(v)), mud);
                __m512d b = _mm512_maskz_sub_pd((__mmask8)(m >> 8), _mm512_cvtps_pd(_mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(v), 1))), mud);
                lo = _mm512_fmadd_pd(a, a, lo);
                hi = _mm512_fmadd_pd(b, b, hi);
            }
        float rstd = (float)(1.0 / sqrt(_mm512_reduce_add_pd(_mm512_add_pd(lo, hi)) / count + (double)eps));
        __m512 mu = _mm512_set1_ps((float)mean);
        const float* fr = film ? film + e * film_se + b * film_sb : 0;
        for (long j = 0; j < cg; j += 16) {
            __mmask16 m = cg - j >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << (cg - j)) - 1u);
            long c = g * cg + j;
            /* z = a x + b0 with a = gamma rstd, b0 = beta - a mean */
            __m512 a = _mm512_mul_ps(load_param(gamma, e * C + c, params_bf16, m), _mm512_set1_ps(rstd));
            __m512 b0 = _mm512_fnmadd_ps(a, mu, load_param(beta, e * C + c, params_bf16, m));
            __m512 s = _mm512_set1_ps(1.0f), fb = _mm512_setzero_ps();
            if (fr) {
                if (film_scale) { s = _mm512_maskz_loadu_ps(m, fr + c); fb = _mm512_maskz_loadu_ps(m, fr + C + c); }
                else fb = _mm512_maskz_loadu_ps(m, fr + c);
            }
            for (long t = 0; t < T; t++) {
                __m512 z = _mm512_fmadd_ps(a, _mm512_maskz_loadu_ps(m, xs + t * C + j), b0);
                _mm512_mask_storeu_ps(ys + t * C + j, m, _mm512_fmadd_ps(s, mish512(z), fb));
            }
        }
    }
    return 0;
}
#elif defined(__AVX2__) && defined(__FMA__)
/* The same computation in 8-lane AVX2: masks are lane vectors (maskload / maskstore), 2ⁿ is
   built in the exponent bits (n ∈ [−126, 127] after the clamp, so it equals vscalefps), and the
   masked-off lanes of the variance pass are cleared by an and. */
static inline __m256 exp256(__m256 x) {
""" + _EXP_BODY.substitute(v="_mm256", vec="__m256", round="_mm256_round_ps") + r"""
    __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
    return _mm256_mul_ps(p, _mm256_castsi256_ps(e));
}
""" + _MISH_VALUE.substitute(v="_mm256", vec="__m256", bits="256") + r"""

static inline __m256 mish256(__m256 z) {
    __m256 y = mish_value256(z);
    return _mm256_blendv_ps(y, z, _mm256_cmp_ps(z, _mm256_set1_ps(20.0f), _CMP_GE_OQ));
}

/* lanes [0, rem) set (rem ≥ 8: all) */
static inline __m256i lane_mask(long rem) {
    return _mm256_cmpgt_epi32(_mm256_set1_epi32((int)(rem < 8 ? rem : 8)), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
}

static inline __m256 load_param(const void* p, long i, int bf16, long rem, __m256i m) {
    if (bf16) {
        uint16_t v[8] = {0};
        for (long l = 0; l < (rem < 8 ? rem : 8); l++) v[l] = ((const uint16_t*)p)[i + l];
        return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(_mm_loadu_si128((const __m128i*)v)), 16));
    }
    return _mm256_maskload_ps((const float*)p + i, m);
}

static inline double hsum256d(__m256d v) {
    __m128d s = _mm_add_pd(_mm256_castpd256_pd128(v), _mm256_extractf128_pd(v, 1));
    return _mm_cvtsd_f64(_mm_add_sd(s, _mm_unpackhi_pd(s, s)));
}

int mof_group_norm_mish(const float* x, float* y, const void* gamma, const void* beta, int params_bf16,
                        const float* film, long film_se, long film_sb, int film_scale,
                        long E, long B, long T, long C, long G, float eps, int nthreads) {
    long cg = C / G;
    #pragma omp parallel for schedule(static) num_threads(nthreads)
    for (long idx = 0; idx < E * B * G; idx++) {
        long g = idx % G, eb = idx / G, e = eb / B, b = eb % B;
        const float* xs = x + eb * T * C + g * cg;
        float* ys = y + eb * T * C + g * cg;
        __m256d lo = _mm256_setzero_pd(), hi = _mm256_setzero_pd();
        for (long t = 0; t < T; t++)
            for (long j = 0; j < cg; j += 8) {
                __m256 v = _mm256_maskload_ps(xs + t * C + j, lane_mask(cg - j));
                lo = _mm256_add_pd(lo, _mm256_cvtps_pd(_mm256_castps256_ps128(v)));
                hi = _mm256_add_pd(hi, _mm256_cvtps_pd(_mm256_extractf128_ps(v, 1)));
            }
        double count = (double)(T * cg);
        double mean = hsum256d(_mm256_add_pd(lo, hi)) / count;
        __m256d mud = _mm256_set1_pd(mean);
        lo = _mm256_setzero_pd(); hi = _mm256_setzero_pd();
        for (long t = 0; t < T; t++)
            for (long j = 0; j < cg; j += 8) {
                __m256i m = lane_mask(cg - j);
                __m256 v = _mm256_maskload_ps(xs + t * C + j, m);
                __m256d mlo = _mm256_castsi256_pd(_mm256_cvtepi32_epi64(_mm256_castsi256_si128(m)));
                __m256d mhi = _mm256_castsi256_pd(_mm256_cvtepi32_epi64(_mm256_extracti128_si256(m, 1)));
                __m256d a = _mm256_and_pd(mlo, _mm256_sub_pd(_mm256_cvtps_pd(_mm256_castps256_ps128(v)), mud));
                __m256d d = _mm256_and_pd(mhi, _mm256_sub_pd(_mm256_cvtps_pd(_mm256_extractf128_ps(v, 1)), mud));
                lo = _mm256_fmadd_pd(a, a, lo);
                hi = _mm256_fmadd_pd(d, d, hi);
            }
        float rstd = (float)(1.0 / sqrt(hsum256d(_mm256_add_pd(lo, hi)) / count + (double)eps));
        __m256 mu = _mm256_set1_ps((float)mean);
        const float* fr = film ? film + e * film_se + b * film_sb : 0;
        for (long j = 0; j < cg; j += 8) {
            __m256i m = lane_mask(cg - j);
            long c = g * cg + j;
            __m256 a = _mm256_mul_ps(load_param(gamma, e * C + c, params_bf16, cg - j, m), _mm256_set1_ps(rstd));
            __m256 b0 = _mm256_fnmadd_ps(a, mu, load_param(beta, e * C + c, params_bf16, cg - j, m));
            __m256 s = _mm256_set1_ps(1.0f), fb = _mm256_setzero_ps();
            if (fr) {
                if (film_scale) { s = _mm256_maskload_ps(fr + c, m); fb = _mm256_maskload_ps(fr + C + c, m); }
                else fb = _mm256_maskload_ps(fr + c, m);
            }
            for (long t = 0; t < T; t++) {
                __m256 z = _mm256_fmadd_ps(a, _mm256_maskload_ps(xs + t * C + j, m), b0);
                _mm256_maskstore_ps(ys + t * C + j, m, _mm256_fmadd_ps(s, mish256(z), fb));
            }
        }
    }
    return 0;
}
#else
#error "the kernel needs AVX-512F, or AVX2 with FMA"
#endif
"""

_ARGTYPES = [ctypes.c_void_p] * 4 + [ctypes.c_int, ctypes.c_void_p, ctypes.c_long, ctypes.c_long, ctypes.c_int] + [ctypes.c_long] * 5 + [
    ctypes.c_float, ctypes.c_int]
_KERNEL = skinny_gemm.LazyKernel(_SOURCE, "mof_group_norm_mish", "kernel", _ARGTYPES)


def kernel_available() -> tuple[bool, str]:
    """(True, e.g. "avx2 kernel") or (False, why not): what `group_norm_mish` runs without autograd."""
    return _KERNEL.available()


def _check(x: torch.Tensor, groups: int, weight: torch.Tensor, bias: torch.Tensor, film: torch.Tensor | None,
           film_scale: bool) -> None:
    if x.ndim != 4:
        raise ValueError(f"x must be (E, B, T, C), got {tuple(x.shape)}")
    e, b, _, c = x.shape
    if groups < 1 or c % groups:
        raise ValueError(f"{c} channels do not split into {groups} groups")
    if weight.shape != (e * c,) or bias.shape != (e * c,):
        raise ValueError(f"weight and bias must be ({e * c},) (E·C), got {tuple(weight.shape)}, {tuple(bias.shape)}")
    if film is not None and (film.ndim != 3 or film.shape[:2] != (e, b) or film.shape[2] != c * (2 if film_scale else 1)):
        raise ValueError(f"film must be ({e}, {b}, {c * (2 if film_scale else 1)}), got {tuple(film.shape)}")


def group_norm_mish_torch(x: torch.Tensor, groups: int, weight: torch.Tensor, bias: torch.Tensor, eps: float,
                          film: torch.Tensor | None = None, film_scale: bool = False) -> torch.Tensor:
    """Reference: the torch operators. x (E, B, T, C); weight, bias (E·C,) the experts'
    concatenated GroupNorm parameters; film (E, B, C·(2 if film_scale else 1)) or None."""
    _check(x, groups, weight, bias, film, film_scale)
    return _torch_path(x, groups, weight, bias, eps, film, film_scale)


def _torch_path(x: torch.Tensor, groups: int, weight: torch.Tensor, bias: torch.Tensor, eps: float,
                film: torch.Tensor | None, film_scale: bool) -> torch.Tensor:
    e, b, t, c = x.shape
    w, bb = weight.to(x.dtype), bias.to(x.dtype)
    # one group_norm over (B, E·C, T) with E·G groups: group e·G + g of sample b is expert e's group g
    z = F.group_norm(x.permute(1, 0, 3, 2).reshape(b, e * c, t), e * groups, w, bb, eps)
    y = F.mish(z.view(b, e, c, t).permute(1, 0, 3, 2))
    if film is None:
        return y.contiguous()
    f = film[:, :, None, :]
    return torch.addcmul(f[..., c:], f[..., :c], y) if film_scale else y + f


def group_norm_mish(x: torch.Tensor, groups: int, weight: torch.Tensor, bias: torch.Tensor, eps: float,
                    film: torch.Tensor | None = None, film_scale: bool = False) -> torch.Tensor:
    """FiLM(Mish(GroupNorm(x))) (module docstring), with the fused kernel when it applies;
    same arguments as `group_norm_mish_torch`. The result is contiguous (E, B, T, C) fp32."""
    _check(x, groups, weight, bias, film, film_scale)
    use_kernel = (
        x.device.type == "cpu" and x.dtype == torch.float32 and weight.dtype in (torch.float32, torch.bfloat16)
        and bias.dtype == weight.dtype and (film is None or film.dtype == torch.float32)
        and not (torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (x, weight, bias, film)))
    )
    lib = _KERNEL.library() if use_kernel else None
    if lib is None:
        return _torch_path(x, groups, weight, bias, eps, film, film_scale)  # checked above
    e, b, t, c = x.shape
    x = x.contiguous()
    weight, bias = weight.contiguous(), bias.contiguous()
    if film is not None and film.stride(2) != 1:
        film = film.contiguous()
    y = torch.empty_like(x)
    lib.mof_group_norm_mish(
        x.data_ptr(), y.data_ptr(), weight.data_ptr(), bias.data_ptr(), int(weight.dtype == torch.bfloat16),
        0 if film is None else film.data_ptr(), 0 if film is None else film.stride(0), 0 if film is None else film.stride(1),
        int(film_scale),
        e, b, t, c, groups, float(eps), torch.get_num_threads(),
    )
    return y
