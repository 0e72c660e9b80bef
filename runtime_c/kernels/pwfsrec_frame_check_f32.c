/* NaN/Inf test and 8-lane float64 flux of a float frame (docs/arithmetic.md section 3). */
#include <math.h>

#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_frame_check_f32(const float *frame, int32_t n_pixels, double *total)
{
    if (frame == NULL || total == NULL || n_pixels <= 0) return PWFSREC_E_ARG;
    for (int32_t p = 0; p < n_pixels; p++)
        if (!isfinite(frame[p])) return PWFSREC_E_NONFINITE_INPUT;
    *total = pwfsrec_lane_sum_f64(frame, NULL, n_pixels);
    return PWFSREC_OK;
}
