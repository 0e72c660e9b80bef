/* The 8-lane float64 sum of docs/arithmetic.md section 3: lane l adds, in increasing i, the values
 * with i mod 8 == l; the lanes then combine as ((0+1)+(2+3))+((4+5)+(6+7)). A fixed tree, so it is
 * reproducible, and 8 independent chains instead of one latency-bound one. */
#include "pwfsrec_kernels.h"

double pwfsrec_lane_sum_f64(const float *v, const int32_t *index, int32_t n)
{
    double l[8] = {0, 0, 0, 0, 0, 0, 0, 0};
    for (int32_t i = 0; i < n; i++) {
        const float x = index ? v[index[i]] : v[i];
        l[i & 7] += (double)x;
    }
    return ((l[0] + l[1]) + (l[2] + l[3])) + ((l[4] + l[5]) + (l[6] + l[7]));
}
