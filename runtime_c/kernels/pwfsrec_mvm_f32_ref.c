/* The reference (portable C99) MVM over float weights: the shared body in pwfsrec_mvm_body_ref.h with
 * the f32 weight load. */
#include "pwfsrec_mvm_body_ref.h"

pwfsrec_status pwfsrec_mvm_f32_ref(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts)
{
    return pwfsrec_mvm_body_ref(op, x, y, part, n_parts, PWFSREC_W_F32);
}
