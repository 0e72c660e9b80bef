#include "pupil.h"

#include <math.h>

int pwfs_pupil_mask(const pwfs_params *p, uint8_t *mask)
{
    const int n = p->pupil_px;
    const double px_per_m = pwfs_params_px_per_m(p);
    const double r_out = 0.5 * p->diameter_m, r_in = 0.5 * p->obstruction_m;
    int count = 0;
    for (int r = 0; r < n; r++) {
        const double y = (r + 0.5 - 0.5 * n) / px_per_m;
        for (int c = 0; c < n; c++) {
            const double x = (c + 0.5 - 0.5 * n) / px_per_m;
            const double rad = sqrt(x * x + y * y);
            const int in = rad <= r_out && rad >= r_in;
            mask[r * n + c] = (uint8_t)in;
            count += in;
        }
    }
    return count;
}

int pwfs_pupil_indices(const pwfs_params *p, const uint8_t *mask, int32_t *idx)
{
    const int n2 = p->pupil_px * p->pupil_px;
    int count = 0;
    for (int i = 0; i < n2; i++)
        if (mask[i]) idx[count++] = i;
    return count;
}
