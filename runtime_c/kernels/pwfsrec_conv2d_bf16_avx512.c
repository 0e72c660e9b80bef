/* AVX-512F conv2d for bf16 convs (in_format BF16X2) on CPUs without AVX512_BF16: each pair word
 * of the input is split into its two bf16 values as floats (the high half masked, the low half
 * shifted up: exact), and each step is an FMA with w_blocked's widened bf16 weights, the odd
 * channel's before the even one's. With MXCSR's FTZ and DAZ set, an FMA computes exactly the step S
 * of docs/arithmetic.md section 4b (one rounding of the exact acc + w x at 24 bits, a result below
 * 2^-126 flushed to a zero of its sign; checked against VDPBF16PS on constructed cases,
 * tests/c/runtime/test_bf16.c), so this kernel gives the bits of pwfsrec_conv2d_bf16_ref. The
 * caller's MXCSR is restored before return; the arithmetic runs in a function of its own, which
 * the compiler does not inline across the MXCSR writes. Per tap and tile: the high halves for all
 * NC channels, then the low halves, so each chain keeps its order with NC x NT accumulators. */
#include <immintrin.h>

#include "pwfsrec_kernels.h"
#include "pwfsrec_conv_groups.h"
#include "pwfsrec_conv_store_avx512.h"

#define CONV_TILES(NC, NT)                                                                          \
static void conv_tiles_##NC##_##NT(const pwfsrec_conv_args *a, const uint32_t *in, void *out,      \
                                   const float *wg, int32_t c0, int32_t t0, int32_t t1)              \
{                                                                                                    \
    const int32_t pairs = (a->cin + 1) / 2, k = a->kernel, pad = a->pad, kk = k * k;              \
    const int32_t rs = a->geom.row_stride, ps = a->geom.plane_stride;                              \
    const int32_t tap0 = pad * rs + pad;            /* tap (0, 0) sits tap0 words before the pixel */ \
    const __m512i hi_mask = _mm512_set1_epi32((int)0xffff0000u);                                    \
    for (int32_t t = t0; t + NT <= t1; t += NT) {                                                    \
        int32_t d[NT];                                                                               \
        for (int j = 0; j < NT; j++) d[j] = a->tile_offset[t + j] - tap0;                           \
        __m512 acc[NT][NC];                                                                          \
        for (int c = 0; c < NC; c++) {                                                               \
            const __m512 b = a->bias ? _mm512_set1_ps(a->bias[c0 + c]) : _mm512_setzero_ps();      \
            for (int j = 0; j < NT; j++) acc[j][c] = b;                                              \
        }                                                                                            \
        for (int32_t p = 0; p < pairs; p++) {                                                        \
            const uint32_t *src = in + (size_t)p * ps;                                               \
            const float *w_lo = wg + (size_t)(2 * p) * kk * NC, *w_hi = w_lo + (size_t)kk * NC;      \
            for (int32_t ky = 0; ky < k; ky++, src += rs) {                                          \
                for (int32_t kx = 0; kx < k; kx++, w_lo += NC, w_hi += NC) {                         \
                    __m512i xw[NT];                                                                  \
                    for (int j = 0; j < NT; j++) xw[j] = _mm512_loadu_si512((const void *)(src + d[j] + kx)); \
                    for (int c = 0; c < NC; c++) {                                                   \
                        const __m512 wv = _mm512_set1_ps(w_hi[c]);                                   \
                        for (int j = 0; j < NT; j++)                                                 \
                            acc[j][c] = _mm512_fmadd_ps(wv, _mm512_castsi512_ps(_mm512_and_si512(xw[j], hi_mask)), acc[j][c]); \
                    }                                                                                \
                    for (int c = 0; c < NC; c++) {                                                   \
                        const __m512 wv = _mm512_set1_ps(w_lo[c]);                                   \
                        for (int j = 0; j < NT; j++)                                                 \
                            acc[j][c] = _mm512_fmadd_ps(wv, _mm512_castsi512_ps(_mm512_slli_epi32(xw[j], 16)), acc[j][c]); \
                    }                                                                                \
                }                                                                                    \
            }                                                                                        \
        }                                                                                            \
        for (int j = 0; j < NT; j++)                                                                 \
            pwfsrec_conv_store_avx512(a, out, c0, NC, acc[j], d[j] + tap0, (__mmask16)a->tile_mask[t + j]); \
    }                                                                                                \
}

PWFSREC_CONV_BLOCKS_AVX512(CONV_TILES)

__attribute__((noinline)) static void conv_groups(const pwfsrec_conv_args *a, const uint32_t *x, void *out,
                                                  int32_t t0, int32_t t1)
{
    const int32_t taps = (a->cin + 1) / 2 * 2 * a->kernel * a->kernel;   /* floats per channel */
    const float *wg = a->w_blocked;
    PWFSREC_CONV_GROUPS_AVX512(a, x, out, wg, taps, t0, t1);
}

pwfsrec_status pwfsrec_conv2d_bf16_avx512(const pwfsrec_op *op, const void *in, void *out, int part, int n_parts)
{
    if (op == NULL || in == NULL || out == NULL) return PWFSREC_E_ARG;
    const pwfsrec_conv_args *a = &op->u.conv;
    if (a->w_blocked == NULL || a->tile_offset == NULL || a->tile_mask == NULL || a->in_format != PWFSREC_T_BF16X2)
        return PWFSREC_E_ARG;
    if (a->pad > a->geom.halo || a->kernel != 2 * a->pad + 1) return PWFSREC_E_ARG;
    int32_t t0, t1;
    pwfsrec_share(a->n_tiles, part, n_parts, &t0, &t1);
    PWFSREC_WITH_FTZ_DAZ(conv_groups(a, (const uint32_t *)in, out, t0, t1));
    return PWFSREC_OK;
}
