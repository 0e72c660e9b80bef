/* The AVX-512 conv kernels' store of one tile: the fused ReLU, then the op's out_format (F32 planes,
 * or BF16X2 pair words: bf16 of channel c low, c+1 high, a missing odd channel +0), masked by the
 * tile's lanes. The bf16 rounding is integer arithmetic on the float bits, the same bits as
 * pwfsrec_f32_to_bf16 (and VCVTNEPS2BF16) without needing AVX512_BF16. */
#ifndef PWFSREC_CONV_STORE_AVX512_H
#define PWFSREC_CONV_STORE_AVX512_H

#include <immintrin.h>

#include "pwfsrec_kernels.h"

static inline __m512i pwfsrec_bf16_bits_avx512(__m512 v)
{
    const __m512i u = _mm512_castps_si512(v);
    const __m512i top = _mm512_srli_epi32(u, 16);
    const __m512i lsb = _mm512_and_si512(top, _mm512_set1_epi32(1));
    __m512i r = _mm512_srli_epi32(_mm512_add_epi32(u, _mm512_add_epi32(_mm512_set1_epi32(0x7fff), lsb)), 16);
    const __mmask16 nan = _mm512_cmpgt_epu32_mask(_mm512_and_si512(u, _mm512_set1_epi32(0x7fffffff)),
                                                  _mm512_set1_epi32(0x7f800000));
    r = _mm512_mask_mov_epi32(r, nan, _mm512_or_si512(top, _mm512_set1_epi32(0x0040)));
    const __mmask16 sub = _mm512_testn_epi32_mask(u, _mm512_set1_epi32(0x7f800000));   /* zero exponent */
    return _mm512_mask_mov_epi32(r, sub, _mm512_and_si512(top, _mm512_set1_epi32(0x8000)));
}

/* acc[0 .. nc-1]: channels c0 .. c0+nc-1 of the 16 pixels at plane offset q (c0 even for BF16X2:
 * channel groups start at even channels) */
static inline void pwfsrec_conv_store_avx512(const pwfsrec_conv_args *a, void *out, int32_t c0, int nc,
                                             const __m512 *acc, int32_t q, __mmask16 m)
{
    const size_t ps = (size_t)a->geom.plane_stride;
    const __m512 zero = _mm512_setzero_ps();
    __m512 v[8];
    for (int c = 0; c < nc; c++) {
        v[c] = acc[c];
        /* (v > 0 ? v : +0): compare-and-zero, not max, so -0 and NaN give +0 */
        if (a->relu) v[c] = _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(v[c], zero, _CMP_GT_OQ), v[c]);
    }
    if (a->out_format != PWFSREC_T_BF16X2) {
        for (int c = 0; c < nc; c++) _mm512_mask_storeu_ps((float *)out + (size_t)(c0 + c) * ps + q, m, v[c]);
        return;
    }
    for (int c = 0; c < nc; c += 2) {
        __m512i w = pwfsrec_bf16_bits_avx512(v[c]);
        if (c + 1 < nc) w = _mm512_or_si512(w, _mm512_slli_epi32(pwfsrec_bf16_bits_avx512(v[c + 1]), 16));
        _mm512_mask_storeu_epi32((uint32_t *)out + (size_t)((c0 + c) / 2) * ps + q, m, w);
    }
}

#endif
