/* AVX512_BF16 conv2d for bf16 convs (in_format BF16X2): the fp32 AVX-512 kernel's scheme with
 * VDPBF16PS, which takes a channel pair per 32-bit lane, so each instruction is two steps of 16
 * chains and the loads per step halve.
 *
 * A tile of a pair plane is 16 words (32 bf16 values, pixel-major); the weights of a tap for the NC
 * channels of a group are NC words of w_bf16x2 ([cin'/2][k][k][group]), each broadcast to every
 * lane. VDPBF16PS computes acc = S(S(acc + hi * hi') + lo * lo') per lane (the odd channel first,
 * each step rounded to nearest even at 24 bits, results below 2^-126 flushed; measured on constructed
 * cases, tests/c/runtime/test_bf16.c): the chain of docs/arithmetic.md section 4b, the same bits as
 * pwfsrec_conv2d_bf16_ref. NC x NT accumulators as in the fp32 kernel hide the instruction's latency.
 * Compiled with -mavx512bf16 on this file only; call only where pwfsrec_cpu_has_avx512_bf16(). */
#include <immintrin.h>

#include "pwfsrec_kernels.h"
#include "pwfsrec_conv_groups.h"
#include "pwfsrec_conv_store_avx512.h"

#define CONV_TILES(NC, NT)                                                                          \
static void conv_tiles_##NC##_##NT(const pwfsrec_conv_args *a, const uint32_t *in, void *out,      \
                                   const uint32_t *wg, int32_t c0, int32_t t0, int32_t t1)           \
{                                                                                                    \
    const int32_t pairs = (a->cin + 1) / 2, k = a->kernel, pad = a->pad;                          \
    const int32_t rs = a->geom.row_stride, ps = a->geom.plane_stride;                              \
    const int32_t tap0 = pad * rs + pad;            /* tap (0, 0) sits tap0 words before the pixel */ \
    for (int32_t t = t0; t + NT <= t1; t += NT) {                                                    \
        int32_t d[NT];                                                                               \
        for (int j = 0; j < NT; j++) d[j] = a->tile_offset[t + j] - tap0;                           \
        __m512 acc[NT][NC];                                                                          \
        for (int c = 0; c < NC; c++) {                                                               \
            const __m512 b = a->bias ? _mm512_set1_ps(a->bias[c0 + c]) : _mm512_setzero_ps();      \
            for (int j = 0; j < NT; j++) acc[j][c] = b;                                              \
        }                                                                                            \
        const uint32_t *wp = wg;                                                                     \
        for (int32_t p = 0; p < pairs; p++) {                                                        \
            const uint32_t *src = in + (size_t)p * ps;                                               \
            for (int32_t ky = 0; ky < k; ky++, src += rs) {                                          \
                for (int32_t kx = 0; kx < k; kx++, wp += NC) {                                       \
                    __m512bh xv[NT];                                                                 \
                    for (int j = 0; j < NT; j++)                                                     \
                        xv[j] = (__m512bh)_mm512_loadu_si512((const void *)(src + d[j] + kx));      \
                    for (int c = 0; c < NC; c++) {                                                   \
                        const __m512bh wv = (__m512bh)_mm512_set1_epi32((int)wp[c]);                \
                        for (int j = 0; j < NT; j++) acc[j][c] = _mm512_dpbf16_ps(acc[j][c], wv, xv[j]); \
                    }                                                                                \
                }                                                                                    \
            }                                                                                        \
        }                                                                                            \
        for (int j = 0; j < NT; j++)                                                                 \
            pwfsrec_conv_store_avx512(a, out, c0, NC, acc[j], d[j] + tap0, (__mmask16)a->tile_mask[t + j]); \
    }                                                                                                \
}

PWFSREC_CONV_BLOCKS_AVX512(CONV_TILES)

pwfsrec_status pwfsrec_conv2d_bf16_avx512bf16(const pwfsrec_op *op, const void *in, void *out, int part,
                                              int n_parts)
{
    if (op == NULL || in == NULL || out == NULL) return PWFSREC_E_ARG;
    const pwfsrec_conv_args *a = &op->u.conv;
    if (a->w_bf16x2 == NULL || a->tile_offset == NULL || a->tile_mask == NULL || a->in_format != PWFSREC_T_BF16X2)
        return PWFSREC_E_ARG;
    if (a->pad > a->geom.halo || a->kernel != 2 * a->pad + 1) return PWFSREC_E_ARG;
    int32_t t0, t1;
    pwfsrec_share(a->n_tiles, part, n_parts, &t0, &t1);
    const uint32_t *x = (const uint32_t *)in;
    const int32_t taps = (a->cin + 1) / 2 * a->kernel * a->kernel;     /* words per channel */
    const uint32_t *wg = a->w_bf16x2;
    PWFSREC_CONV_GROUPS_AVX512(a, x, out, wg, taps, t0, t1);
    return PWFSREC_OK;
}
