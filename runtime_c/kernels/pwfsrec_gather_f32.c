/* Pupil-mask gather: out[j] = in[index[j]], index already re-addressed into the padded tensor. */
#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_gather_f32(const pwfsrec_op *op, const float *in, float *out, int part, int n_parts)
{
    if (op == NULL || in == NULL || out == NULL || op->u.gather.index == NULL || op->u.gather.n < 0) return PWFSREC_E_ARG;
    int32_t j0, j1;
    pwfsrec_share(op->u.gather.n, part, n_parts, &j0, &j1);
    const int32_t *idx = op->u.gather.index;
    for (int32_t j = j0; j < j1; j++) out[j] = in[idx[j]];
    return PWFSREC_OK;
}
