/* Exact integer flux over the four pupils' valid pixels (docs/arithmetic.md section 5, step 2). */
#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_slopes_sum_u16(const pwfsrec_op *op, const uint16_t *frame, uint64_t *sum)
{
    if (op == NULL || frame == NULL || sum == NULL || op->u.pre.valid == NULL || op->u.pre.n_valid <= 0) return PWFSREC_E_ARG;
    const int32_t n = 4 * op->u.pre.n_valid;
    uint64_t s = 0;             /* at most 4 * 2^20 pixels of 65535: no overflow */
    for (int32_t i = 0; i < n; i++) s += frame[op->u.pre.valid[i]];
    *sum = s;
    return PWFSREC_OK;
}
