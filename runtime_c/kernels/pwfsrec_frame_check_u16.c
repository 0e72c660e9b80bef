/* Saturation test and exact integer flux of a raw frame (docs/arithmetic.md section 3, steps 1-2). */
#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_frame_check_u16(const uint16_t *frame, int32_t n_pixels, uint32_t saturation_adu,
                                       uint64_t *total)
{
    if (frame == NULL || total == NULL || n_pixels <= 0) return PWFSREC_E_ARG;
    /* 32-bit partial sums cannot overflow: 65535 * 65536 < 2^32, so flush every 65536 pixels. */
    uint64_t sum = 0;
    unsigned saturated = 0;
    for (int32_t p0 = 0; p0 < n_pixels; p0 += 65536) {
        const int32_t p1 = (n_pixels - p0 > 65536) ? p0 + 65536 : n_pixels;
        uint32_t part = 0;
        for (int32_t p = p0; p < p1; p++) {
            part += frame[p];
            saturated |= (unsigned)(frame[p] >= saturation_adu);
        }
        sum += part;
    }
    if (saturated) return PWFSREC_E_SATURATED;
    if (sum == 0) return PWFSREC_E_NO_FLUX;
    *total = sum;
    return PWFSREC_OK;
}
