/* AVX-512 conv2d: vectorised across output pixels and output channels, never across a reduction.
 *
 * The plane is treated as one flat row-major array of row_stride-wide rows, so every tap is a fixed
 * offset (ky - pad) * row_stride + (kx - pad) and a 16-pixel tile is one unaligned load; the tiles
 * are the generator's list of the conv's support (tile_offset), and lanes outside the support (the
 * halo among them) are masked off at the store (tile_mask), so they are never written: the halo
 * stays zero, and the tiles' other lanes compute from whatever the input holds there and are
 * dropped. A block of NT tiles loads each tile from its own offset. Each output channel group keeps
 * NC x NT accumulators (24 zmm for 8 channels x 3 tiles, 16 for 4x4 and 2x8, 8 for the 1-channel projection) so that enough
 * independent chains hide the 4-cycle FMA latency: per tap, NT loads and NC*NT FMAs with broadcast
 * weights ([cin][k][k][group] layout: the NC weights of a tap are contiguous).
 * Each accumulator is one output's chain in (ci, ky, kx) order from its bias: same bits as the
 * reference. The store (pwfsrec_conv_store_avx512.h) writes the op's out_format. Unit of work:
 * 16-pixel tiles. */
#include <immintrin.h>

#include "pwfsrec_kernels.h"
#include "pwfsrec_conv_groups.h"
#include "pwfsrec_conv_store_avx512.h"

#define CONV_TILES(NC, NT)                                                                          \
static void conv_tiles_##NC##_##NT(const pwfsrec_conv_args *a, const float *in, void *out,         \
                                   const float *wg, int32_t c0, int32_t t0, int32_t t1)              \
{                                                                                                    \
    const int32_t cin = a->cin, k = a->kernel, pad = a->pad;                                      \
    const int32_t rs = a->geom.row_stride, ps = a->geom.plane_stride;                              \
    const __m512 zero = _mm512_setzero_ps();                                                         \
    const int32_t tap0 = pad * rs + pad;            /* tap (0, 0) sits tap0 floats before the pixel */ \
    for (int32_t t = t0; t + NT <= t1; t += NT) {                                                    \
        int32_t d[NT];                                                                               \
        for (int j = 0; j < NT; j++) d[j] = a->tile_offset[t + j] - tap0;                           \
        __m512 acc[NT][NC];                                                                          \
        for (int c = 0; c < NC; c++) {                                                               \
            const __m512 b = a->bias ? _mm512_set1_ps(a->bias[c0 + c]) : zero;                     \
            for (int j = 0; j < NT; j++) acc[j][c] = b;                                              \
        }                                                                                            \
        const float *wp = wg;                                                                        \
        for (int32_t ci = 0; ci < cin; ci++) {                                                       \
            const float *src = in + (size_t)ci * ps;                                                 \
            for (int32_t ky = 0; ky < k; ky++, src += rs) {                                          \
                for (int32_t kx = 0; kx < k; kx++, wp += NC) {                                       \
                    __m512 xv[NT];                                                                   \
                    for (int j = 0; j < NT; j++) xv[j] = _mm512_loadu_ps(src + d[j] + kx);           \
                    for (int c = 0; c < NC; c++) {                                                   \
                        const __m512 wv = _mm512_set1_ps(wp[c]);                                     \
                        for (int j = 0; j < NT; j++) acc[j][c] = _mm512_fmadd_ps(wv, xv[j], acc[j][c]); \
                    }                                                                                \
                }                                                                                    \
            }                                                                                        \
        }                                                                                            \
        for (int j = 0; j < NT; j++)                                                                 \
            pwfsrec_conv_store_avx512(a, out, c0, NC, acc[j], d[j] + tap0, (__mmask16)a->tile_mask[t + j]); \
    }                                                                                                \
}

PWFSREC_CONV_BLOCKS_AVX512(CONV_TILES)

pwfsrec_status pwfsrec_conv2d_f32_avx512(const pwfsrec_op *op, const float *in, void *out, int part, int n_parts)
{
    if (op == NULL || in == NULL || out == NULL) return PWFSREC_E_ARG;
    const pwfsrec_conv_args *a = &op->u.conv;
    if (a->w_blocked == NULL || a->tile_offset == NULL || a->tile_mask == NULL || a->in_format != PWFSREC_T_F32)
        return PWFSREC_E_ARG;
    if (a->pad > a->geom.halo || a->kernel != 2 * a->pad + 1) return PWFSREC_E_ARG;
    int32_t t0, t1;
    pwfsrec_share(a->n_tiles, part, n_parts, &t0, &t1);
    const int32_t taps = a->cin * a->kernel * a->kernel;
    const float *wg = a->w_blocked;
    PWFSREC_CONV_GROUPS_AVX512(a, in, out, wg, taps, t0, t1);
    return PWFSREC_OK;
}
