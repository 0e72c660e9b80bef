/* AVX2 + FMA version of pwfsrec_preprocess_u16_ref: 8 pixels per step, uint16 -> int32 -> float
 * (exact), one fma each (vfmsub: RN(I*scale - ref) = fma(I, scale, -ref)); the last partial step
 * of a segment is done with scalar fmaf (AVX2 has no masked 16-bit load). Same bits. Compiled with
 * -mavx2 -mfma -mf16c on this file only. */
#include <immintrin.h>
#include <math.h>

#include "pwfsrec_kernels.h"
#include "pwfsrec_preprocess_map.h"

pwfsrec_status pwfsrec_preprocess_u16_avx2(const pwfsrec_op *op, const uint16_t *frame, float scale,
                                           float *out, int part, int n_parts)
{
    pwfsrec_pre_map map;
    if (op == NULL || frame == NULL || out == NULL || pwfsrec_pre_map_init(op, &map) != 0) return PWFSREC_E_ARG;
    int32_t r0, r1;
    pwfsrec_share(map.frame_h, part, n_parts, &r0, &r1);
    const __m256 sv = _mm256_set1_ps(scale);
    for (int32_t r = r0; r < r1; r++) {
        for (int32_t s = 0; s < map.n_seg; s++) {
            const int32_t src = r * map.frame_w + s * map.seg_w;
            float *dst = out + pwfsrec_pre_map_dst(&map, r, s);
            int32_t c = 0;
            for (; c + 8 <= map.seg_w; c += 8) {
                const __m128i raw = _mm_loadu_si128((const __m128i *)(frame + src + c));
                const __m256 iv = _mm256_cvtepi32_ps(_mm256_cvtepu16_epi32(raw));
                const __m256 ref = _mm256_loadu_ps(op->u.pre.ref + src + c);
                _mm256_storeu_ps(dst + c, _mm256_fmsub_ps(iv, sv, ref));
            }
            for (; c < map.seg_w; c++) dst[c] = fmaf((float)frame[src + c], scale, -op->u.pre.ref[src + c]);
        }
    }
    return PWFSREC_OK;
}
