/* The AVX-512 MVM over bfloat16 weights: the shared body in pwfsrec_mvm_body_avx512.h with
 * the bf16 weight load. */
#include "pwfsrec_mvm_body_avx512.h"

pwfsrec_status pwfsrec_mvm_bf16_avx512(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts)
{
    return pwfsrec_mvm_body_avx512(op, x, y, part, n_parts, PWFSREC_W_BF16);
}
