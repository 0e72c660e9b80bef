/* Elementwise sum, out[i] = a[i] + b[i] (one correctly rounded f32 add; docs/arithmetic.md
 * section 6): the hybrid path's linear estimate plus the network's correction. Unit = values. */
#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_add_f32(const pwfsrec_op *op, const float *a, const float *b, float *out, int part,
                               int n_parts)
{
    if (op == NULL || a == NULL || b == NULL || out == NULL || op->u.add.n_values <= 0) return PWFSREC_E_ARG;
    int32_t i0, i1;
    pwfsrec_share(op->u.add.n_values, part, n_parts, &i0, &i1);
    for (int32_t i = i0; i < i1; i++) out[i] = a[i] + b[i];
    return PWFSREC_OK;
}
