/* The store of one conv output value in the op's out_format (pwfsrec_model.h): a float of plane co
 * (F32), or the half of co's pair word (BF16X2: bf16 bits, even channel low, odd high). Portable
 * (words, not byte halves); the reference kernels' store. With odd cout the last pair's high half is written +0 with the
 * low one, so the pair plane never holds an older tensor's bits there. */
#ifndef PWFSREC_CONV_STORE_H
#define PWFSREC_CONV_STORE_H

#include "pwfsrec_kernels.h"

static inline void pwfsrec_conv_store_ref(const pwfsrec_conv_args *a, void *out, int32_t co, int32_t q, float v)
{
    const size_t ps = (size_t)a->geom.plane_stride;
    if (a->out_format != PWFSREC_T_BF16X2) {
        ((float *)out)[(size_t)co * ps + (size_t)q] = v;
        return;
    }
    uint32_t *word = (uint32_t *)out + (size_t)(co / 2) * ps + (size_t)q;
    const uint32_t b = pwfsrec_f32_to_bf16(v);
    /* channels of a pixel are stored in increasing order, so the even one's write comes first */
    if (co & 1) *word = (*word & 0xffffu) | (b << 16);
    else *word = (co == a->cout - 1) ? b : ((*word & 0xffff0000u) | b);
}

#endif
