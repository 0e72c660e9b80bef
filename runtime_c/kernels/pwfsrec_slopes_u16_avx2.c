/* AVX2 version of pwfsrec_slopes_u16_ref: pwfsrec_slopes_u16_avx512's scheme at 8 indices per step
 * (32-bit words ending at each pixel gathered, the pixel in the high half; index 0 read alone), the
 * exact integer numerators, one fma each: the same bits. */
#include <immintrin.h>

#include "pwfsrec_kernels.h"

/* the lane mask of the first n of 8 lanes */
static inline __m256i first_lanes(int32_t n)
{
    return _mm256_cmpgt_epi32(_mm256_set1_epi32(n), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
}

static inline __m256i gather_u16(const uint16_t *frame, const int32_t *idx_p, __m256i m)
{
    const __m256i idx = _mm256_maskload_epi32((const int *)idx_p, m);
    const __m256i at0 = _mm256_and_si256(m, _mm256_cmpeq_epi32(idx, _mm256_setzero_si256()));
    const __m256i off = _mm256_sub_epi32(_mm256_add_epi32(idx, idx), _mm256_set1_epi32(2));
    __m256i w = _mm256_mask_i32gather_epi32(_mm256_setzero_si256(), (const int *)(const void *)frame, off,
                                            _mm256_andnot_si256(at0, m), 1);
    w = _mm256_srli_epi32(w, 16);
    return _mm256_blendv_epi8(w, _mm256_set1_epi32((int)frame[0]), at0);
}

pwfsrec_status pwfsrec_slopes_u16_avx2(const pwfsrec_op *op, const uint16_t *frame, float inv_n,
                                       float *out, int part, int n_parts)
{
    if (op == NULL || frame == NULL || out == NULL || op->u.pre.valid == NULL || op->u.pre.ref == NULL) return PWFSREC_E_ARG;
    const int32_t nv = op->u.pre.n_valid;
    const int32_t *v1 = op->u.pre.valid, *v2 = v1 + nv, *v3 = v2 + nv, *v4 = v3 + nv;
    const float *ref = op->u.pre.ref;
    int32_t j0, j1;
    pwfsrec_share(nv, part, n_parts, &j0, &j1);
    const __m256 inv = _mm256_set1_ps(inv_n);
    for (int32_t j = j0; j < j1; j += 8) {
        const __m256i m = first_lanes(j1 - j);
        const __m256i a1 = gather_u16(frame, v1 + j, m), a2 = gather_u16(frame, v2 + j, m);
        const __m256i a3 = gather_u16(frame, v3 + j, m), a4 = gather_u16(frame, v4 + j, m);
        /* |n| < 2^18: exact in int32 and in float, in any order */
        const __m256i nx = _mm256_sub_epi32(_mm256_add_epi32(a1, a4), _mm256_add_epi32(a2, a3));
        const __m256i ny = _mm256_sub_epi32(_mm256_add_epi32(a1, a2), _mm256_add_epi32(a4, a3));
        const __m256 rx = _mm256_maskload_ps(ref + j, m), ry = _mm256_maskload_ps(ref + nv + j, m);
        _mm256_maskstore_ps(out + j, m, _mm256_fmsub_ps(_mm256_cvtepi32_ps(nx), inv, rx));
        _mm256_maskstore_ps(out + nv + j, m, _mm256_fmsub_ps(_mm256_cvtepi32_ps(ny), inv, ry));
    }
    return PWFSREC_OK;
}
