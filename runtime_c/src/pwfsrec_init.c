/* Start-up and shutdown (not real-time): descriptor validation, workspace zeroing and prefaulting,
 * kernel selection; memory locking, pinning and the worker thread are the platform layer's
 * (pwfsrec_platform.h), so this file is plain C99. */
#include <float.h>
#include <math.h>
#include <string.h>

#include "pwfsrec_internal.h"
#include "pwfsrec_kernels.h"
#include "pwfsrec_platform.h"

void pwfsrec_options_default(pwfsrec_options *opt)
{
    if (opt == NULL) return;
    opt->threads = 2;
    opt->start_worker = 1;
    opt->worker_cpu = 1;
    opt->caller_cpu = -1;
    opt->kernels = PWFSREC_KERNELS_AUTO;
    opt->idle = PWFSREC_IDLE_SPIN;
    opt->lock_memory = 0;
    opt->sched_fifo = 0;
}

size_t pwfsrec_ctx_bytes(const pwfsrec_model *model)
{
    return model ? sizeof(pwfsrec_ctx) + model->workspace_bytes + PWFSREC_ALIGN_BYTES : 0;
}

/* A conv's tiles: each starts between the first and the last real pixel of the plane (so its taps,
 * at most pad rows and columns away, stay inside the plane) and after the previous one ends (no
 * pixel is computed twice, so the parts never write the same float), and each mask bit names a real
 * pixel (so no kernel ever writes the zero halo). */
static int tiles_ok(const pwfsrec_conv_args *a)
{
    const int64_t rs = a->geom.row_stride, halo = a->geom.halo;
    const int64_t first = halo * rs + halo, last = (halo + a->geom.h - 1) * rs + halo + a->geom.w - 1;
    int64_t next = first;
    for (int32_t t = 0; t < a->n_tiles; t++) {
        const int64_t q0 = a->tile_offset[t];
        if (q0 < next || q0 > last || a->tile_mask[t] == 0) return 0;
        for (int l = 0; l < PWFSREC_LANES; l++) {
            const int64_t y = (q0 + l) / rs - halo, x = (q0 + l) % rs - halo;
            if (((a->tile_mask[t] >> l) & 1u) && (y >= a->geom.h || x < 0 || x >= a->geom.w)) return 0;
        }
        next = q0 + PWFSREC_LANES;
    }
    return 1;
}

/* A GAIN op's flux bins: 0 counts as 1, so a descriptor that leaves the field zero (one generated
 * for a model without flux bins) schedules on the RSS alone. */
static int32_t gain_flux_bins(const pwfsrec_gain_args *a)
{
    return a->n_flux_bins > 1 ? a->n_flux_bins : 1;
}

/* Its shape bins per flux bin, likewise: 0 counts as 1 (no shape axis), so descriptors written
 * before the shape fields existed keep their tables. */
static int32_t gain_shape_bins(const pwfsrec_gain_args *a)
{
    return a->n_shape_bins > 1 ? a->n_shape_bins : 1;
}

/* e[0 .. n-1] finite, > 0 and strictly ascending (the kernels count edges below a value, which is
 * a bin index only for ascending edges); n <= 0 needs nothing. */
static int ascending_positive(const float *e, int32_t n)
{
    for (int32_t k = 0; k < n; k++)
        if (!(e[k] > 0.0f) || !isfinite(e[k]) || (k > 0 && !(e[k] > e[k - 1]))) return 0;
    return 1;
}

/* The last float an op touches, to check the generator's plan against workspace_bytes; and every
 * range its argument struct documents (pwfsrec_model.h), so the kernels need no checks. */
static int op_fits(const pwfsrec_op *op, size_t ws_floats)
{
    int64_t in_end = 0, out_end = 0;
    switch (op->type) {
    case PWFSREC_OP_PRE_CNN: {
        const pwfsrec_pre_args *a = &op->u.pre;
        const int32_t frame_planes = a->layout == PWFSREC_LAYOUT_QUADRANTS ? 4 : 1;
        if (a->ref == NULL || a->geom.h <= 0 || a->geom.w <= 0 || a->geom.halo < 0 ||
            a->geom.row_stride != a->geom.w + 2 * a->geom.halo ||
            a->geom.plane_stride < (int64_t)(a->geom.h + 2 * a->geom.halo) * a->geom.row_stride)
            return 0;
        /* a flux plane is the one channel after the frame's (docs/arithmetic.md section 3 step 6),
         * with finite positive constants, so its value is finite and it overwrites no frame pixel */
        if (a->flux_plane != 0 && (a->flux_plane != frame_planes || !isfinite(a->flux_k) || !(a->flux_k > 0.0f) ||
                                   !isfinite(a->flux_max) || !(a->flux_max > 0.0f)))
            return 0;
        out_end = op->out + (frame_planes + (a->flux_plane != 0)) * (int64_t)a->geom.plane_stride;
        break;
    }
    case PWFSREC_OP_PRE_FRAME: {
        const pwfsrec_pre_args *a = &op->u.pre;
        if (a->ref == NULL || a->geom.h <= 0 || a->geom.w <= 0) return 0;
        out_end = op->out + (int64_t)a->geom.h * a->geom.w;
        break;
    }
    case PWFSREC_OP_PRE_SLOPES: {
        const pwfsrec_pre_args *a = &op->u.pre;
        if (a->ref == NULL || a->valid == NULL || a->n_valid <= 0) return 0;
        out_end = op->out + 2 * (int64_t)a->n_valid;
        break;
    }
    case PWFSREC_OP_CONV2D: {
        const pwfsrec_conv_args *a = &op->u.conv;
        const int64_t planes = (int64_t)a->geom.plane_stride;
        const int fmt_ok = (a->in_format == PWFSREC_T_F32 || a->in_format == PWFSREC_T_BF16X2) &&
                           (a->out_format == PWFSREC_T_F32 || a->out_format == PWFSREC_T_BF16X2) &&
                           ((a->in_format == PWFSREC_T_BF16X2) == (a->w_bf16x2 != NULL));
        if (!fmt_ok || a->w_oihw == NULL || a->w_blocked == NULL || a->tile_offset == NULL || a->tile_mask == NULL ||
            a->cin <= 0 || a->cout <= 0 || a->kernel != 2 * a->pad + 1 || a->pad > a->geom.halo ||
            a->geom.h <= 0 || a->geom.w <= 0 || a->geom.row_stride != a->geom.w + 2 * a->geom.halo ||
            planes < (int64_t)(a->geom.h + 2 * a->geom.halo) * a->geom.row_stride + 16 || a->n_tiles < 0 ||
            !tiles_ok(a))
            return 0;
        /* a BF16X2 tensor: one plane of 32-bit words per channel pair */
        in_end = op->in + (a->in_format == PWFSREC_T_BF16X2 ? (a->cin + 1) / 2 : a->cin) * planes;
        out_end = op->out + (a->out_format == PWFSREC_T_BF16X2 ? (a->cout + 1) / 2 : a->cout) * planes;
        break;
    }
    case PWFSREC_OP_RELU:
        in_end = out_end = op->in + (int64_t)op->u.relu.count;
        break;
    case PWFSREC_OP_GATHER:
        if (op->u.gather.index == NULL || op->u.gather.n <= 0) return 0;
        out_end = op->out + (int64_t)op->u.gather.n;
        break;
    case PWFSREC_OP_LINEAR: {
        const pwfsrec_linear_args *a = &op->u.linear;
        if (a->w_rows16 == NULL || a->n_in <= 0 || a->n_out <= 0 || a->n_blocks != (a->n_out + 15) / 16 ||
            a->wtype < PWFSREC_W_F32 || a->wtype > PWFSREC_W_BF16)
            return 0;
        in_end = op->in + (int64_t)a->n_in;
        out_end = op->out + 16 * (int64_t)a->n_blocks;
        break;
    }
    case PWFSREC_OP_GAIN: {
        const pwfsrec_gain_args *a = &op->u.gain;
        const int32_t nf = gain_flux_bins(a);
        const int32_t ns = gain_shape_bins(a);
        if (a->gains == NULL || a->n_values <= 0 || a->n_bins < 1 || a->n_flux_bins < 0 || a->n_shape_bins < 0 ||
            (a->n_bins > 1 && a->edge2 == NULL) || (nf > 1 && a->flux_edges == NULL))
            return 0;
        if (ns > 1 && (a->shape_edge2 == NULL || a->shape_from < 1 || a->shape_from > a->n_values - 1)) return 0;
        /* each (flux, shape) cell's RSS edges and the flux edges: finite, > 0, strictly ascending */
        for (int32_t c = 0; c < nf * ns; c++)
            if (!ascending_positive(a->edge2 ? a->edge2 + (size_t)c * (size_t)(a->n_bins - 1) : NULL, a->n_bins - 1))
                return 0;
        if (!ascending_positive(a->flux_edges, nf - 1)) return 0;
        /* each flux bin's shape edges: ascending in (0, 1], since a share of the RSS is at most 1 */
        if (ns > 1)
            for (int32_t f = 0; f < nf; f++) {
                const float *q2 = a->shape_edge2 + (size_t)f * (size_t)(ns - 1);
                if (!ascending_positive(q2, ns - 1) || !(q2[ns - 2] <= 1.0f)) return 0;
            }
        in_end = op->in + (int64_t)a->n_values;
        out_end = op->out + (int64_t)a->n_values;
        /* out must not overlap in: the other part reads all of in for rss2 while this one writes */
        if (op->out < in_end && op->in < out_end) return 0;
        break;
    }
    case PWFSREC_OP_ADD: {
        const pwfsrec_add_args *a = &op->u.add;
        if (a->n_values <= 0 || a->in2 < 0 || a->in2 + (int64_t)a->n_values > (int64_t)ws_floats) return 0;
        in_end = op->in + (int64_t)a->n_values;
        out_end = op->out + (int64_t)a->n_values;
        break;
    }
    case PWFSREC_OP_GATE: {
        const pwfsrec_gate_args *a = &op->u.gate;
        const int32_t nf = a->n_flux_bins > 1 ? a->n_flux_bins : 1;
        if (a->n_values <= 0 || a->n_flux_bins < 0 || a->lo2 == NULL || a->hi2 == NULL || a->inv_span2 == NULL ||
            (nf > 1 && a->flux_edges == NULL) || a->in2 < 0 || a->in2 + (int64_t)a->n_values > (int64_t)ws_floats)
            return 0;
        if (!ascending_positive(a->flux_edges, nf - 1)) return 0;
        /* per flux bin: finite thresholds, 0 < lo2 <= hi2; the blend's factor finite and > 0, and
         * exactly 0 for a switch */
        for (int32_t f = 0; f < nf; f++) {
            const float lo2 = a->lo2[f], hi2 = a->hi2[f], inv = a->inv_span2[f];
            if (!(lo2 > 0.0f && lo2 <= hi2 && hi2 <= FLT_MAX)) return 0;
            if (lo2 == hi2 ? inv != 0.0f : !(inv > 0.0f && inv <= FLT_MAX)) return 0;
        }
        in_end = op->in + (int64_t)a->n_values;
        out_end = op->out + (int64_t)a->n_values;
        /* out must overlap neither input: the other part reads all of in2 for rss2, and in for its share */
        if ((op->out < in_end && op->in < out_end) ||
            (op->out < a->in2 + (int64_t)a->n_values && a->in2 < out_end)) return 0;
        break;
    }
    default:
        return 0;
    }
    return op->in >= 0 && op->out >= 0 && in_end <= (int64_t)ws_floats && out_end <= (int64_t)ws_floats;
}

static int model_ok(const pwfsrec_model *m)
{
    if (m->abi != PWFSREC_MODEL_ABI || m->frame_h <= 0 || m->frame_w <= 0 || m->cnn.n_ops <= 0) return 0;
    const size_t ws_floats = m->workspace_bytes / sizeof(float);
    for (int p = 0; p < PWFSREC_N_PATHS; p++) {
        const pwfsrec_program *g = pwfsrec_program_of(m, (pwfsrec_path)p);
        if (g->n_ops == 0) continue;
        if (g->ops == NULL || g->n_out <= 0 || g->out < 0 || (size_t)g->out + (size_t)g->n_out > ws_floats) return 0;
        const int32_t t0 = g->ops[0].type;
        if (t0 != PWFSREC_OP_PRE_CNN && t0 != PWFSREC_OP_PRE_FRAME && t0 != PWFSREC_OP_PRE_SLOPES) return 0;
        int n_pre = 0;      /* the first op preprocesses; the hybrid has a second one (its CNN's) */
        int have_slopes = 0;
        for (int32_t k = 0; k < g->n_ops; k++) {
            const pwfsrec_op *op = &g->ops[k];
            if (!op_fits(op, ws_floats)) return 0;
            if (op->type <= PWFSREC_OP_PRE_SLOPES && ++n_pre > PWFSREC_MAX_PRE_OPS) return 0;
            have_slopes |= op->type == PWFSREC_OP_PRE_SLOPES;
            /* flux bins are chosen by a PRE_SLOPES op's scale: without one there is none to use */
            if (op->type == PWFSREC_OP_GAIN && gain_flux_bins(&op->u.gain) > 1 && !have_slopes) return 0;
            if (op->type == PWFSREC_OP_GATE && op->u.gate.n_flux_bins > 1 && !have_slopes) return 0;
        }
    }
    return 1;
}

/* Read one byte per page so the first real-time frame takes no page faults on weights. */
static void prefault(const void *p, size_t bytes)
{
    if (p == NULL) return;
    const volatile unsigned char *c = (const volatile unsigned char *)p;
    unsigned char sink = 0;
    for (size_t i = 0; i < bytes; i += 4096) sink ^= c[i];
    if (bytes) sink ^= c[bytes - 1];
    (void)sink;
}

static void prefault_model(const pwfsrec_model *m)
{
    for (int p = 0; p < PWFSREC_N_PATHS; p++) {
        const pwfsrec_program *g = pwfsrec_program_of(m, (pwfsrec_path)p);
        for (int32_t k = 0; k < g->n_ops; k++) {
            const pwfsrec_op *op = &g->ops[k];
            if (op->type == PWFSREC_OP_LINEAR) {
                const pwfsrec_linear_args *a = &op->u.linear;
                const size_t el = a->wtype == PWFSREC_W_F32 ? 4 : 2;
                prefault(a->w_rows16, (size_t)a->n_blocks * 16 * (size_t)a->n_in * el);
            } else if (op->type == PWFSREC_OP_GATHER) {
                prefault(op->u.gather.index, (size_t)op->u.gather.n * sizeof(int32_t));
            } else if (op->type == PWFSREC_OP_CONV2D) {
                const pwfsrec_conv_args *a = &op->u.conv;
                const size_t cin = a->in_format == PWFSREC_T_BF16X2 ? (size_t)(a->cin + 1) / 2 * 2 : (size_t)a->cin;
                const size_t nw = (size_t)a->cout * cin * a->kernel * a->kernel * sizeof(float);
                prefault(a->w_oihw, nw);
                prefault(a->w_blocked, nw);
                if (a->w_bf16x2) prefault(a->w_bf16x2, nw / 2);
            } else if (op->type == PWFSREC_OP_GAIN) {
                const pwfsrec_gain_args *a = &op->u.gain;
                const size_t cells = (size_t)gain_flux_bins(a) * (size_t)gain_shape_bins(a);
                prefault(a->gains, cells * (size_t)a->n_bins * (size_t)a->n_values * sizeof(float));
                if (a->edge2) prefault(a->edge2, cells * (size_t)(a->n_bins - 1) * sizeof(float));
                if (gain_shape_bins(a) > 1)
                    prefault(a->shape_edge2, (size_t)gain_flux_bins(a) * (size_t)(a->n_shape_bins - 1) * sizeof(float));
            }
        }
    }
}

pwfsrec_status pwfsrec_init(pwfsrec_ctx *ctx, size_t ctx_bytes, const pwfsrec_model *model,
                            const pwfsrec_options *opt)
{
    if (ctx == NULL || model == NULL) return PWFSREC_E_NULL;
    pwfsrec_options o;
    if (opt) o = *opt; else pwfsrec_options_default(&o);
    if (!model_ok(model)) return PWFSREC_E_MODEL;
    if (ctx_bytes < pwfsrec_ctx_bytes(model)) return PWFSREC_E_CTX_SIZE;
    if ((o.threads != 1 && o.threads != 2) || o.kernels < PWFSREC_KERNELS_AUTO || o.kernels > PWFSREC_KERNELS_AVX512_BF16 ||
        (o.idle != PWFSREC_IDLE_SPIN && o.idle != PWFSREC_IDLE_YIELD))
        return PWFSREC_E_ARG;
    const int avx512 = pwfsrec_cpu_has_avx512();
    const int avx2 = pwfsrec_cpu_has_avx2();
    const int avx512_bf16 = pwfsrec_cpu_has_avx512_bf16();
    if (o.kernels == PWFSREC_KERNELS_AVX512_BF16 && !avx512_bf16) return PWFSREC_E_CPU;
    if (o.kernels == PWFSREC_KERNELS_AVX512 && !avx512) return PWFSREC_E_CPU;
    if (o.kernels == PWFSREC_KERNELS_AVX2 && !avx2) return PWFSREC_E_CPU;
    if (!pwfsrec_fpenv_ok()) return PWFSREC_E_FPENV;

    memset(ctx, 0, sizeof *ctx);
    uintptr_t base = (uintptr_t)((unsigned char *)ctx + sizeof *ctx);
    base = (base + PWFSREC_ALIGN_BYTES - 1) & ~(uintptr_t)(PWFSREC_ALIGN_BYTES - 1);
    ctx->ws = (float *)base;
    memset(ctx->ws, 0, model->workspace_bytes);   /* zero halos, and touches every workspace page */
    ctx->model = model;
    ctx->threads = o.threads;
    ctx->idle = o.idle;
    if (o.kernels == PWFSREC_KERNELS_AUTO)
        ctx->kernels = avx512_bf16 ? PWFSREC_KERNELS_AVX512_BF16 : avx512 ? PWFSREC_KERNELS_AVX512
                     : avx2 ? PWFSREC_KERNELS_AVX2 : PWFSREC_KERNELS_REF;
    else
        ctx->kernels = o.kernels;   /* REF, or a SIMD variant checked above */
    if (ctx->kernels == PWFSREC_KERNELS_AVX512 || ctx->kernels == PWFSREC_KERNELS_AVX512_BF16)
        ctx->info |= PWFSREC_INFO_AVX512;
    if (ctx->kernels == PWFSREC_KERNELS_AVX512_BF16) ctx->info |= PWFSREC_INFO_AVX512_BF16;
    if (ctx->kernels == PWFSREC_KERNELS_AVX2) ctx->info |= PWFSREC_INFO_AVX2;
    prefault_model(model);
    const pwfsrec_status st = pwfsrec_platform_start(ctx, &o);
    if (st != PWFSREC_OK) {
        memset(ctx, 0, sizeof *ctx);
        return st;
    }
    __atomic_store_n(&ctx->magic, PWFSREC_MAGIC, __ATOMIC_RELEASE);
    return PWFSREC_OK;
}

pwfsrec_status pwfsrec_shutdown(pwfsrec_ctx *ctx)
{
    if (ctx == NULL) return PWFSREC_E_NULL;
    if (ctx->magic != PWFSREC_MAGIC) return PWFSREC_E_NOT_INIT;
    if (ctx->have_worker) {
        pwfsrec_platform_stop(ctx);
        ctx->have_worker = 0;
    }
    ctx->magic = 0;
    return PWFSREC_OK;
}
