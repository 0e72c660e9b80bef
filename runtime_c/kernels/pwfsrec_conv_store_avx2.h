/* The AVX2 conv kernels' store of one 8-lane half tile: the fused ReLU, then the op's out_format
 * (F32 planes, or BF16X2 pair words: bf16 of channel c low, c+1 high, a missing odd channel +0),
 * masked by the half tile's lanes (vmaskmov). The bf16 rounding is integer arithmetic on the float
 * bits, the same bits as pwfsrec_f32_to_bf16. */
#ifndef PWFSREC_CONV_STORE_AVX2_H
#define PWFSREC_CONV_STORE_AVX2_H

#include <immintrin.h>

#include "pwfsrec_kernels.h"

/* the 8 bits of a tile mask that belong to half h, as a vmaskmov lane mask */
static inline __m256i pwfsrec_half_mask_avx2(uint16_t tile_mask, int h)
{
    const __m256i bit = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    const __m256i m = _mm256_set1_epi32((int)((tile_mask >> (8 * h)) & 0xFFu));
    return _mm256_cmpeq_epi32(_mm256_and_si256(m, bit), bit);
}

static inline __m256i pwfsrec_bf16_bits_avx2(__m256 v)
{
    const __m256i u = _mm256_castps_si256(v);
    const __m256i top = _mm256_srli_epi32(u, 16);
    const __m256i lsb = _mm256_and_si256(top, _mm256_set1_epi32(1));
    const __m256i rne = _mm256_srli_epi32(_mm256_add_epi32(u, _mm256_add_epi32(_mm256_set1_epi32(0x7fff), lsb)), 16);
    /* signed compare is right here: |u| < 2^31 */
    const __m256i nan = _mm256_cmpgt_epi32(_mm256_and_si256(u, _mm256_set1_epi32(0x7fffffff)),
                                           _mm256_set1_epi32(0x7f800000));
    const __m256i sub = _mm256_cmpeq_epi32(_mm256_and_si256(u, _mm256_set1_epi32(0x7f800000)), _mm256_setzero_si256());
    __m256i r = _mm256_blendv_epi8(rne, _mm256_or_si256(top, _mm256_set1_epi32(0x0040)), nan);
    return _mm256_blendv_epi8(r, _mm256_and_si256(top, _mm256_set1_epi32(0x8000)), sub);
}

/* acc[0 .. nc-1]: channels c0 .. c0+nc-1 of the 8 pixels at plane offset q */
static inline void pwfsrec_conv_store_avx2(const pwfsrec_conv_args *a, void *out, int32_t c0, int nc,
                                           const __m256 *acc, int32_t q, __m256i m)
{
    const size_t ps = (size_t)a->geom.plane_stride;
    const __m256 zero = _mm256_setzero_ps();
    __m256 v[4];
    for (int c = 0; c < nc; c++) {
        v[c] = acc[c];
        /* (v > 0 ? v : +0): compare-and-zero, not max, so -0 and NaN give +0 */
        if (a->relu) v[c] = _mm256_and_ps(v[c], _mm256_cmp_ps(v[c], zero, _CMP_GT_OQ));
    }
    if (a->out_format != PWFSREC_T_BF16X2) {
        for (int c = 0; c < nc; c++) _mm256_maskstore_ps((float *)out + (size_t)(c0 + c) * ps + q, m, v[c]);
        return;
    }
    for (int c = 0; c < nc; c += 2) {
        __m256i w = pwfsrec_bf16_bits_avx2(v[c]);
        if (c + 1 < nc) w = _mm256_or_si256(w, _mm256_slli_epi32(pwfsrec_bf16_bits_avx2(v[c + 1]), 16));
        _mm256_maskstore_epi32((int *)((uint32_t *)out + (size_t)((c0 + c) / 2) * ps + q), m, w);
    }
}

#endif
