/* Standalone ReLU, in place: (v > 0 ? v : +0), so -0 and NaN become +0 (docs/arithmetic.md). */
#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_relu_f32(const pwfsrec_op *op, float *buf, int part, int n_parts)
{
    if (op == NULL || buf == NULL || op->u.relu.count < 0) return PWFSREC_E_ARG;
    int32_t i0, i1;
    pwfsrec_share(op->u.relu.count, part, n_parts, &i0, &i1);
    for (int32_t i = i0; i < i1; i++) buf[i] = (buf[i] > 0.0f) ? buf[i] : 0.0f;
    return PWFSREC_OK;
}
