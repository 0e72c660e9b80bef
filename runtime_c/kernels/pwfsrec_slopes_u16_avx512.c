/* AVX-512 version of pwfsrec_slopes_u16_ref: 16 valid-pixel indices per step, the four pupils'
 * pixels gathered as 32-bit words ending at each pixel (byte offset 2 idx - 2, the pixel in the
 * high half: a word starting at the pixel could read past the frame's last one, and the frame size
 * is not the op's), the exact integer numerators, then one fma each: the same bits. A pixel at
 * index 0 has no word ending at it; such lanes are read one by one. */
#include <immintrin.h>

#include "pwfsrec_kernels.h"

/* frame[idx] of 16 indices (m: the lanes in use), as int32 */
static inline __m512i gather_u16(const uint16_t *frame, __m512i idx, __mmask16 m)
{
    const __mmask16 at0 = _mm512_mask_cmpeq_epi32_mask(m, idx, _mm512_setzero_si512());
    const __m512i off = _mm512_sub_epi32(_mm512_add_epi32(idx, idx), _mm512_set1_epi32(2));
    __m512i w = _mm512_mask_i32gather_epi32(_mm512_setzero_si512(), (__mmask16)(m & ~at0), off,
                                            (const void *)frame, 1);
    w = _mm512_srli_epi32(w, 16);
    if (at0) w = _mm512_mask_mov_epi32(w, at0, _mm512_set1_epi32((int)frame[0]));
    return w;
}

pwfsrec_status pwfsrec_slopes_u16_avx512(const pwfsrec_op *op, const uint16_t *frame, float inv_n,
                                         float *out, int part, int n_parts)
{
    if (op == NULL || frame == NULL || out == NULL || op->u.pre.valid == NULL || op->u.pre.ref == NULL) return PWFSREC_E_ARG;
    const int32_t nv = op->u.pre.n_valid;
    const int32_t *v1 = op->u.pre.valid, *v2 = v1 + nv, *v3 = v2 + nv, *v4 = v3 + nv;
    const float *ref = op->u.pre.ref;
    int32_t j0, j1;
    pwfsrec_share(nv, part, n_parts, &j0, &j1);
    const __m512 inv = _mm512_set1_ps(inv_n);
    for (int32_t j = j0; j < j1; j += 16) {
        const int32_t n = (j1 - j >= 16) ? 16 : j1 - j;
        const __mmask16 m = (__mmask16)((1u << n) - 1u);
        const __m512i a1 = gather_u16(frame, _mm512_maskz_loadu_epi32(m, v1 + j), m);
        const __m512i a2 = gather_u16(frame, _mm512_maskz_loadu_epi32(m, v2 + j), m);
        const __m512i a3 = gather_u16(frame, _mm512_maskz_loadu_epi32(m, v3 + j), m);
        const __m512i a4 = gather_u16(frame, _mm512_maskz_loadu_epi32(m, v4 + j), m);
        /* |n| < 2^18: exact in int32 and in float, in any order */
        const __m512i nx = _mm512_sub_epi32(_mm512_add_epi32(a1, a4), _mm512_add_epi32(a2, a3));
        const __m512i ny = _mm512_sub_epi32(_mm512_add_epi32(a1, a2), _mm512_add_epi32(a4, a3));
        const __m512 sx = _mm512_fmsub_ps(_mm512_cvtepi32_ps(nx), inv, _mm512_maskz_loadu_ps(m, ref + j));
        const __m512 sy = _mm512_fmsub_ps(_mm512_cvtepi32_ps(ny), inv, _mm512_maskz_loadu_ps(m, ref + nv + j));
        _mm512_mask_storeu_ps(out + j, m, sx);               /* RN(n inv - ref) = fma(n, inv, -ref) */
        _mm512_mask_storeu_ps(out + nv + j, m, sy);
    }
    return PWFSREC_OK;
}
