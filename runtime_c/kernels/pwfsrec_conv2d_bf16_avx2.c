/* AVX2 + FMA conv2d for bf16 convs (in_format BF16X2): the scheme of pwfsrec_conv2d_bf16_avx512 at
 * 256 bits (tiles as two 8-lane halves, NC x 2NT = 8 accumulators, the 8-channel group as two
 * 4-channel passes with weight stride WS), each pair word split into its two bf16 values as floats
 * and each step an FMA under MXCSR's FTZ and DAZ, the odd channel first: the step S of
 * docs/arithmetic.md section 4b, the bits of pwfsrec_conv2d_bf16_ref. The caller's MXCSR is
 * restored before return. Compiled with -mavx2 -mfma -mf16c on this file only. */
#include <immintrin.h>

#include "pwfsrec_kernels.h"
#include "pwfsrec_conv_groups.h"
#include "pwfsrec_conv_store_avx2.h"

#define CONV_TILES(NC, NT)                                                                          \
static void conv_tiles_##NC##_##NT(const pwfsrec_conv_args *a, const uint32_t *in, void *out,      \
                                   const float *wg, int32_t ws, int32_t c0, int32_t t0, int32_t t1) \
{                                                                                                    \
    const int32_t pairs = (a->cin + 1) / 2, k = a->kernel, pad = a->pad, kk = k * k;              \
    const int32_t rs = a->geom.row_stride, ps = a->geom.plane_stride;                              \
    const int32_t tap0 = pad * rs + pad;            /* tap (0, 0) sits tap0 words before the pixel */ \
    const __m256i hi_mask = _mm256_set1_epi32((int)0xffff0000u);                                    \
    for (int32_t t = t0; t + NT <= t1; t += NT) {                                                    \
        int32_t d[NT];                                                                               \
        for (int j = 0; j < NT; j++) d[j] = a->tile_offset[t + j] - tap0;                           \
        __m256 acc[2 * NT][NC];                                                                      \
        for (int c = 0; c < NC; c++) {                                                               \
            const __m256 b = a->bias ? _mm256_set1_ps(a->bias[c0 + c]) : _mm256_setzero_ps();      \
            for (int j = 0; j < 2 * NT; j++) acc[j][c] = b;                                          \
        }                                                                                            \
        for (int32_t p = 0; p < pairs; p++) {                                                        \
            const uint32_t *src = in + (size_t)p * ps;                                               \
            const float *w_lo = wg + (size_t)(2 * p) * kk * ws, *w_hi = w_lo + (size_t)kk * ws;      \
            for (int32_t ky = 0; ky < k; ky++, src += rs) {                                          \
                for (int32_t kx = 0; kx < k; kx++, w_lo += ws, w_hi += ws) {                         \
                    __m256 wh[NC], wl[NC];                                                           \
                    for (int c = 0; c < NC; c++) {                                                   \
                        wh[c] = _mm256_broadcast_ss(w_hi + c);                                       \
                        wl[c] = _mm256_broadcast_ss(w_lo + c);                                       \
                    }                                                                                \
                    for (int j = 0; j < 2 * NT; j++) {                                               \
                        const __m256i xw = _mm256_loadu_si256((const __m256i *)(src + d[j / 2] + 8 * (j % 2) + kx)); \
                        const __m256 xh = _mm256_castsi256_ps(_mm256_and_si256(xw, hi_mask));       \
                        const __m256 xl = _mm256_castsi256_ps(_mm256_slli_epi32(xw, 16));           \
                        for (int c = 0; c < NC; c++) {                                               \
                            acc[j][c] = _mm256_fmadd_ps(wh[c], xh, acc[j][c]);                       \
                            acc[j][c] = _mm256_fmadd_ps(wl[c], xl, acc[j][c]);                       \
                        }                                                                            \
                    }                                                                                \
                }                                                                                    \
            }                                                                                        \
        }                                                                                            \
        for (int j = 0; j < 2 * NT; j++)                                                             \
            pwfsrec_conv_store_avx2(a, out, c0, NC, acc[j], d[j / 2] + 8 * (j % 2) + tap0,            \
                                    pwfsrec_half_mask_avx2(a->tile_mask[t + j / 2], j % 2));          \
    }                                                                                                \
}

PWFSREC_CONV_BLOCKS_AVX2(CONV_TILES)

__attribute__((noinline)) static void conv_groups(const pwfsrec_conv_args *a, const uint32_t *x, void *out,
                                                  int32_t t0, int32_t t1)
{
    const int32_t taps = (a->cin + 1) / 2 * 2 * a->kernel * a->kernel;   /* floats per channel */
    const float *wg = a->w_blocked;
    PWFSREC_CONV_GROUPS_AVX2(a, x, out, wg, taps, t0, t1);
}

pwfsrec_status pwfsrec_conv2d_bf16_avx2(const pwfsrec_op *op, const void *in, void *out, int part, int n_parts)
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
