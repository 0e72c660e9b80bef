/* The flux plane of a PRE_CNN op (docs/arithmetic.md section 3 step 6): every real pixel of plane
 * flux_plane holds v = min(sqrtf(RN32(scale * flux_k)), flux_max), with the frame's CNN scale. One
 * value per frame, so there is nothing to vectorise; the stores split by rows like the
 * preprocessing's. The halo is never written, so it stays the zero that init put there. */
#include <math.h>

#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_flux_plane_f32(const pwfsrec_op *op, float scale, float *out, int part, int n_parts)
{
    if (op == NULL || out == NULL || op->type != PWFSREC_OP_PRE_CNN) return PWFSREC_E_ARG;
    const pwfsrec_pre_args *a = &op->u.pre;
    if (a->flux_plane == 0) return PWFSREC_OK;
    if (a->flux_plane < 0 || a->geom.h <= 0 || a->geom.w <= 0) return PWFSREC_E_ARG;
    /* sqrtf is the correctly rounded IEEE square root; the comparison keeps flux_max for a NaN */
    const float root = sqrtf(scale * a->flux_k);
    const float v = (root < a->flux_max) ? root : a->flux_max;
    float *plane = out + (size_t)a->flux_plane * (size_t)a->geom.plane_stride;
    int32_t r0, r1;
    pwfsrec_share(a->geom.h, part, n_parts, &r0, &r1);
    for (int32_t r = r0; r < r1; r++) {
        float *row = plane + (size_t)(r + a->geom.halo) * (size_t)a->geom.row_stride + (size_t)a->geom.halo;
        for (int32_t c = 0; c < a->geom.w; c++) row[c] = v;
    }
    return PWFSREC_OK;
}
