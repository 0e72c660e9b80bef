/* AVX-512 version of pwfsrec_frame_check_u16: 32 pixels per step. Integer sums are exact in any
 * order, so the verdict and the total are the reference's. */
#include <immintrin.h>

#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_frame_check_u16_avx512(const uint16_t *frame, int32_t n_pixels, uint32_t saturation_adu,
                                              uint64_t *total)
{
    if (frame == NULL || total == NULL || n_pixels <= 0) return PWFSREC_E_ARG;
    const int can_saturate = saturation_adu <= 0xFFFFu;     /* else no uint16 pixel reaches it */
    const __m512i sat = _mm512_set1_epi16((short)(can_saturate ? saturation_adu : 0u));
    const __m512i low16 = _mm512_set1_epi32(0xFFFF);
    __mmask32 saturated = 0;
    uint64_t sum = 0;
    /* a 32-bit lane gains at most 2 x 65535 per step: 1,024 steps (32,768 pixels) stay below 2^28 */
    for (int32_t p0 = 0; p0 < n_pixels; p0 += 32768) {
        const int32_t p1 = (n_pixels - p0 > 32768) ? p0 + 32768 : n_pixels;
        __m512i acc = _mm512_setzero_si512();
        for (int32_t p = p0; p < p1; p += 32) {
            const int32_t nv = (p1 - p >= 32) ? 32 : p1 - p;
            const __mmask32 m = (nv == 32) ? 0xFFFFFFFFu : ((1u << nv) - 1u);
            const __m512i v = _mm512_maskz_loadu_epi16(m, frame + p);
            if (can_saturate) saturated |= _mm512_mask_cmpge_epu16_mask(m, v, sat);
            acc = _mm512_add_epi32(acc, _mm512_add_epi32(_mm512_and_si512(v, low16), _mm512_srli_epi32(v, 16)));
        }
        const __m512i wide = _mm512_add_epi64(_mm512_cvtepu32_epi64(_mm512_castsi512_si256(acc)),
                                              _mm512_cvtepu32_epi64(_mm512_extracti64x4_epi64(acc, 1)));
        sum += (uint64_t)_mm512_reduce_add_epi64(wide);
    }
    if (saturated) return PWFSREC_E_SATURATED;
    if (sum == 0) return PWFSREC_E_NO_FLUX;
    *total = sum;
    return PWFSREC_OK;
}
