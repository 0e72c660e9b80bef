/* Float-frame version of pwfsrec_preprocess_u16_ref: x = fma(I, scale, -ref). */
#include <math.h>

#include "pwfsrec_kernels.h"
#include "pwfsrec_preprocess_map.h"

pwfsrec_status pwfsrec_preprocess_f32_ref(const pwfsrec_op *op, const float *frame, float scale,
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
                dst[c] = fmaf(frame[src + c], scale, -op->u.pre.ref[src + c]);
        }
    }
    return PWFSREC_OK;
}
