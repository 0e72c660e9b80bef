/* Slopes from a raw frame (docs/arithmetic.md section 5): exact integer numerators, then
 * s = fma((float)numerator, inv_n, -ref). Unit of work: valid-pixel index j (both Sx and Sy). */
#include <math.h>

#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_slopes_u16_ref(const pwfsrec_op *op, const uint16_t *frame, float inv_n,
                                      float *out, int part, int n_parts)
{
    if (op == NULL || frame == NULL || out == NULL || op->u.pre.valid == NULL || op->u.pre.ref == NULL) return PWFSREC_E_ARG;
    const int32_t nv = op->u.pre.n_valid;
    const int32_t *v1 = op->u.pre.valid, *v2 = v1 + nv, *v3 = v2 + nv, *v4 = v3 + nv;
    int32_t j0, j1;
    pwfsrec_share(nv, part, n_parts, &j0, &j1);
    for (int32_t j = j0; j < j1; j++) {
        const int32_t a1 = frame[v1[j]], a2 = frame[v2[j]], a3 = frame[v3[j]], a4 = frame[v4[j]];
        const int32_t nx = a1 - a2 + a4 - a3, ny = a1 - a4 + a2 - a3;   /* |n| < 2^18: exact in float */
        out[j] = fmaf((float)nx, inv_n, -op->u.pre.ref[j]);
        out[nv + j] = fmaf((float)ny, inv_n, -op->u.pre.ref[nv + j]);
    }
    return PWFSREC_OK;
}
