/* AVX-512 version of pwfsrec_preprocess_u16_ref: 16 pixels per step, uint16 -> int32 -> float
 * (exact), one fma each; the last partial step of a segment is masked. Same bits. */
#include <immintrin.h>

#include "pwfsrec_kernels.h"
#include "pwfsrec_preprocess_map.h"

pwfsrec_status pwfsrec_preprocess_u16_avx512(const pwfsrec_op *op, const uint16_t *frame, float scale,
                                             float *out, int part, int n_parts)
{
    pwfsrec_pre_map map;
    if (op == NULL || frame == NULL || out == NULL || pwfsrec_pre_map_init(op, &map) != 0) return PWFSREC_E_ARG;
    int32_t r0, r1;
    pwfsrec_share(map.frame_h, part, n_parts, &r0, &r1);
    const __m512 sv = _mm512_set1_ps(scale);
    for (int32_t r = r0; r < r1; r++) {
        for (int32_t s = 0; s < map.n_seg; s++) {
            const int32_t src = r * map.frame_w + s * map.seg_w;
            float *dst = out + pwfsrec_pre_map_dst(&map, r, s);
            for (int32_t c = 0; c < map.seg_w; c += 16) {
                const int32_t nv = (map.seg_w - c >= 16) ? 16 : map.seg_w - c;
                const __mmask16 m = (__mmask16)((1u << nv) - 1u);
                const __m256i raw = _mm256_maskz_loadu_epi16(m, frame + src + c);
                const __m512 iv = _mm512_cvtepi32_ps(_mm512_cvtepu16_epi32(raw));
                const __m512 ref = _mm512_maskz_loadu_ps(m, op->u.pre.ref + src + c);
                const __m512 v = _mm512_fmsub_ps(iv, sv, ref);   /* RN(I*scale - ref) = fma(I, scale, -ref) */
                _mm512_mask_storeu_ps(dst + c, m, v);
            }
        }
    }
    return PWFSREC_OK;
}
