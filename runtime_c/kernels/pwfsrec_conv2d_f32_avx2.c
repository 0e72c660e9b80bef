/* AVX2 + FMA conv2d: the AVX-512 kernel's scheme at 256 bits, vectorised across output pixels and
 * output channels, never across a reduction.
 *
 * The unit of work is still the generator's 16-pixel tile of the flat row-major plane (tile_offset,
 * tile_mask, n_tiles: the conv's support), each tile as two 8-lane halves: half h is lanes
 * [8h, 8h + 8) of the tile and is stored with the matching 8 bits of tile_mask (vmaskmovps), so
 * neither the zero halo nor any pixel outside the support is ever written.
 * Each pass keeps NC x 2NT = 8 ymm accumulators (4 channels x 1 tile, 2 x 2, 1 x 4) so 8
 * independent chains hide the FMA latency within the 16 ymm registers; the 8-channel group of the
 * [cin][k][k][group] weight layout runs as two 4-channel passes (weight stride WS = group size).
 * Each accumulator lane is one output's chain in (ci, ky, kx) order from its bias: the same bits as
 * pwfsrec_conv2d_f32_ref and _avx512; the store (pwfsrec_conv_store_avx2.h) writes the op's
 * out_format. Compiled with -mavx2 -mfma -mf16c on this file only. */
#include <immintrin.h>

#include "pwfsrec_kernels.h"
#include "pwfsrec_conv_groups.h"
#include "pwfsrec_conv_store_avx2.h"

#define CONV_TILES(NC, NT)                                                                          \
static void conv_tiles_##NC##_##NT(const pwfsrec_conv_args *a, const float *in, void *out,         \
                                   const float *wg, int32_t ws, int32_t c0, int32_t t0, int32_t t1) \
{                                                                                                    \
    const int32_t cin = a->cin, k = a->kernel, pad = a->pad;                                      \
    const int32_t rs = a->geom.row_stride, ps = a->geom.plane_stride;                              \
    const __m256 zero = _mm256_setzero_ps();                                                         \
    const int32_t tap0 = pad * rs + pad;            /* tap (0, 0) sits tap0 floats before the pixel */ \
    for (int32_t t = t0; t + NT <= t1; t += NT) {                                                    \
        int32_t d[NT];                                                                               \
        for (int j = 0; j < NT; j++) d[j] = a->tile_offset[t + j] - tap0;                           \
        __m256 acc[2 * NT][NC];                                                                      \
        for (int c = 0; c < NC; c++) {                                                               \
            const __m256 b = a->bias ? _mm256_set1_ps(a->bias[c0 + c]) : zero;                     \
            for (int j = 0; j < 2 * NT; j++) acc[j][c] = b;                                          \
        }                                                                                            \
        const float *wp = wg;                                                                        \
        for (int32_t ci = 0; ci < cin; ci++) {                                                       \
            const float *src = in + (size_t)ci * ps;                                                 \
            for (int32_t ky = 0; ky < k; ky++, src += rs) {                                          \
                for (int32_t kx = 0; kx < k; kx++, wp += ws) {                                       \
                    __m256 wv[NC];                                                                   \
                    for (int c = 0; c < NC; c++) wv[c] = _mm256_broadcast_ss(wp + c);                \
                    for (int j = 0; j < 2 * NT; j++) {                                               \
                        const __m256 xv = _mm256_loadu_ps(src + d[j / 2] + 8 * (j % 2) + kx);        \
                        for (int c = 0; c < NC; c++) acc[j][c] = _mm256_fmadd_ps(wv[c], xv, acc[j][c]); \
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

pwfsrec_status pwfsrec_conv2d_f32_avx2(const pwfsrec_op *op, const float *in, void *out, int part, int n_parts)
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
    PWFSREC_CONV_GROUPS_AVX2(a, in, out, wg, taps, t0, t1);
    return PWFSREC_OK;
}
