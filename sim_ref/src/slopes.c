#include "slopes.h"

#include <math.h>

void pwfs_pupil_image_origin(const pwfs_params *p, int image, int *row, int *col)
{
    /* I1 = (+x,+y), I2 = (-x,+y), I3 = (-x,-y), I4 = (+x,-y); x = column, y = row. */
    static const int SX[4] = {+1, -1, -1, +1}, SY[4] = {+1, +1, -1, -1};
    const int half = p->detector_px / 2, r = p->pupil_det_px / 2;
    *col = half + SX[image] * p->pupil_offset_det_px - r;
    *row = half + SY[image] * p->pupil_offset_det_px - r;
}

int pwfs_valid_pixels(const pwfs_params *p, const float *flat_frame, int32_t *valid)
{
    const int n = p->pupil_det_px, det = p->detector_px;
    int r0[4], c0[4];
    for (int k = 0; k < 4; k++) pwfs_pupil_image_origin(p, k, &r0[k], &c0[k]);
    double smax = 0;
    for (int i = 0; i < n * n; i++) {
        double s = 0;
        for (int k = 0; k < 4; k++) s += flat_frame[(r0[k] + i / n) * det + c0[k] + i % n];
        if (s > smax) smax = s;
    }
    int count = 0;
    for (int i = 0; i < n * n; i++) {
        double s = 0;
        for (int k = 0; k < 4; k++) s += flat_frame[(r0[k] + i / n) * det + c0[k] + i % n];
        if (s >= p->valid_threshold * smax) count++;
    }
    int j = 0;
    for (int i = 0; i < n * n; i++) {
        double s = 0;
        for (int k = 0; k < 4; k++) s += flat_frame[(r0[k] + i / n) * det + c0[k] + i % n];
        if (s < p->valid_threshold * smax) continue;
        for (int k = 0; k < 4; k++) valid[k * count + j] = (r0[k] + i / n) * det + c0[k] + i % n;
        j++;
    }
    return count;
}

void pwfs_slopes(const int32_t *valid, int n_valid, const float *frame, const float *ref_slopes,
                 float *slopes)
{
    const int32_t *v1 = valid, *v2 = valid + n_valid, *v3 = valid + 2 * n_valid,
                  *v4 = valid + 3 * n_valid;
    double total = 0;
    for (int i = 0; i < n_valid; i++)
        total += (double)frame[v1[i]] + frame[v2[i]] + frame[v3[i]] + frame[v4[i]];
    /* Global normalisation by the mean flux per valid pixel (not per pixel): robust at low flux. */
    const double inv_n = total > 0 ? n_valid / total : 0.0;
    for (int i = 0; i < n_valid; i++) {
        const double i1 = frame[v1[i]], i2 = frame[v2[i]], i3 = frame[v3[i]], i4 = frame[v4[i]];
        slopes[i] = (float)((i1 - i2 + i4 - i3) * inv_n);
        slopes[n_valid + i] = (float)((i1 - i4 + i2 - i3) * inv_n);
    }
    if (ref_slopes)
        for (int i = 0; i < 2 * n_valid; i++) slopes[i] -= ref_slopes[i];
}

void pwfs_reduced_intensity(const float *frame, const float *ref_norm, int n, float *di)
{
    double total = 0;
    for (int i = 0; i < n; i++) total += frame[i];
    const double inv = total > 0 ? 1.0 / total : 0.0;
    for (int i = 0; i < n; i++) di[i] = (float)(frame[i] * inv - ref_norm[i]);
}

int pwfs_pupil_footprint(const pwfs_params *p, uint8_t *footprint)
{
    const int det = p->detector_px, n = p->pupil_det_px;
    const double r_out = 0.5 * n, r_in = 0.5 * n * p->obstruction_m / p->diameter_m;
    int count = 0;
    for (int i = 0; i < det * det; i++) footprint[i] = 0;
    for (int k = 0; k < 4; k++) {
        int r0, c0;
        pwfs_pupil_image_origin(p, k, &r0, &c0);
        for (int r = 0; r < n; r++)
            for (int c = 0; c < n; c++) {
                const double x = c + 0.5 - 0.5 * n, y = r + 0.5 - 0.5 * n;
                const double rad = sqrt(x * x + y * y);
                if (rad <= r_out && rad >= r_in) {
                    footprint[(r0 + r) * det + c0 + c] = 1;
                    count++;
                }
            }
    }
    return count;
}

double pwfs_flux_fraction(const uint8_t *footprint, const float *frame, int n)
{
    double s = 0;
    for (int i = 0; i < n; i++)
        if (footprint[i]) s += frame[i];
    return s;
}
