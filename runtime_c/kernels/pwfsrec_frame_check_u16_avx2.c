/* AVX2 version of pwfsrec_frame_check_u16: 16 pixels per step, the tail scalar. Integer sums are
 * exact in any order, so the verdict and the total are the reference's. */
#include <immintrin.h>

#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_frame_check_u16_avx2(const uint16_t *frame, int32_t n_pixels, uint32_t saturation_adu,
                                            uint64_t *total)
{
    if (frame == NULL || total == NULL || n_pixels <= 0) return PWFSREC_E_ARG;
    const int can_saturate = saturation_adu <= 0xFFFFu;     /* else no uint16 pixel reaches it */
    const __m256i sat = _mm256_set1_epi16((short)(can_saturate ? saturation_adu : 0u));
    const __m256i low16 = _mm256_set1_epi32(0xFFFF);
    __m256i saturated = _mm256_setzero_si256();
    uint64_t sum = 0;
    unsigned tail_saturated = 0;
    /* a 32-bit lane gains at most 2 x 65535 per step: 2,048 steps (32,768 pixels) stay below 2^28 */
    for (int32_t p0 = 0; p0 < n_pixels; p0 += 32768) {
        const int32_t p1 = (n_pixels - p0 > 32768) ? p0 + 32768 : n_pixels;
        __m256i acc = _mm256_setzero_si256();
        int32_t p = p0;
        for (; p + 16 <= p1; p += 16) {
            const __m256i v = _mm256_loadu_si256((const __m256i *)(frame + p));
            /* v >= sat (unsigned) <=> max(v, sat) == v */
            if (can_saturate) saturated = _mm256_or_si256(saturated, _mm256_cmpeq_epi16(_mm256_max_epu16(v, sat), v));
            acc = _mm256_add_epi32(acc, _mm256_add_epi32(_mm256_and_si256(v, low16), _mm256_srli_epi32(v, 16)));
        }
        uint32_t lanes[8];
        _mm256_storeu_si256((__m256i *)lanes, acc);
        for (int i = 0; i < 8; i++) sum += lanes[i];
        for (; p < p1; p++) {
            sum += frame[p];
            tail_saturated |= (unsigned)(frame[p] >= saturation_adu);
        }
    }
    if (tail_saturated || !_mm256_testz_si256(saturated, saturated)) return PWFSREC_E_SATURATED;
    if (sum == 0) return PWFSREC_E_NO_FLUX;
    *total = sum;
    return PWFSREC_OK;
}
