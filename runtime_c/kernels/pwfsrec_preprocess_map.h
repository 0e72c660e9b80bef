/* Internal: where row r, segment s of the frame lands in a preprocess op's output. A frame row is
 * one segment (FULL, PRE_FRAME) or two half-rows (QUADRANTS: channel 2*qr + qc). */
#ifndef PWFSREC_PREPROCESS_MAP_H
#define PWFSREC_PREPROCESS_MAP_H

#include "pwfsrec_model.h"

typedef struct {
    int32_t frame_h, frame_w, n_seg, seg_w, tile_h;
    int32_t halo, row_stride, plane_stride, padded;
} pwfsrec_pre_map;

static inline int pwfsrec_pre_map_init(const pwfsrec_op *op, pwfsrec_pre_map *m)
{
    const pwfsrec_pre_args *a = &op->u.pre;
    if (a->ref == NULL) return -1;
    if (op->type == PWFSREC_OP_PRE_FRAME) {
        /* the frame path has no tensor geometry: geom.h/w of the frame are given by the op's geom */
        m->frame_h = a->geom.h; m->frame_w = a->geom.w; m->n_seg = 1; m->seg_w = a->geom.w;
        m->tile_h = a->geom.h; m->halo = 0; m->row_stride = a->geom.w; m->plane_stride = 0; m->padded = 0;
        return (m->frame_h > 0 && m->frame_w > 0) ? 0 : -1;
    }
    if (op->type != PWFSREC_OP_PRE_CNN || a->geom.h <= 0 || a->geom.w <= 0) return -1;
    const int quad = a->layout == PWFSREC_LAYOUT_QUADRANTS;
    m->frame_h = quad ? 2 * a->geom.h : a->geom.h;
    m->frame_w = quad ? 2 * a->geom.w : a->geom.w;
    m->n_seg = quad ? 2 : 1;
    m->seg_w = a->geom.w;
    m->tile_h = a->geom.h;
    m->halo = a->geom.halo; m->row_stride = a->geom.row_stride; m->plane_stride = a->geom.plane_stride;
    m->padded = 1;
    return 0;
}

static inline int32_t pwfsrec_pre_map_dst(const pwfsrec_pre_map *m, int32_t r, int32_t s)
{
    if (!m->padded) return r * m->frame_w + s * m->seg_w;
    const int32_t qr = r / m->tile_h, y = r % m->tile_h;
    const int32_t ch = 2 * qr + s;                 /* FULL: qr = 0, s = 0 -> channel 0 */
    return ch * m->plane_stride + (y + m->halo) * m->row_stride + m->halo;
}

#endif
