/* x = fma((float)I, scale, -ref) (docs/arithmetic.md section 3 step 4), written to the op's layout:
 * PRE_FRAME: a contiguous H*W vector; PRE_CNN: the padded planar input tensor, the frame's four
 * quadrants as four channels when the layout is QUADRANTS. Unit of work: frame rows. */
#include <math.h>

#include "pwfsrec_kernels.h"
#include "pwfsrec_preprocess_map.h"

pwfsrec_status pwfsrec_preprocess_u16_ref(const pwfsrec_op *op, const uint16_t *frame, float scale,
                                          float *out, int part, int n_parts)
{
    pwfsrec_pre_map map;
    if (op == NULL || frame == NULL || out == NULL || pwfsrec_pre_map_init(op, &map) != 0) return PWFSREC_E_ARG;
    int32_t r0, r1;
    pwfsrec_share(map.frame_h, part, n_parts, &r0, &r1);
    for (int32_t r = r0; r < r1; r++) {
        for (int32_t s = 0; s < map.n_seg; s++) {
            const int32_t src = r * map.frame_w + s * map.seg_w;
            float *dst = out + pwfsrec_pre_map_dst(&map, r, s);
            for (int32_t c = 0; c < map.seg_w; c++)
                dst[c] = fmaf((float)frame[src + c], scale, -op->u.pre.ref[src + c]);
        }
    }
    return PWFSREC_OK;
}
