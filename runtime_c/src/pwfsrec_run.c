/* The hot path: validate the frame, run a program's ops with a spin barrier between them, check
 * and copy out the modes. No allocation, no system call, no lock: the two parts only ever meet at
 * pwfsrec_barrier (two epoch counters on separate cache lines, acquire/release atomics). */
#include <math.h>
#include <string.h>
#if defined(__x86_64__)
#include <xmmintrin.h>
#else
#include <fenv.h>
#endif

#include "pwfsrec_internal.h"
#include "pwfsrec_kernels.h"

void pwfsrec_cpu_relax(void)
{
#if defined(__x86_64__)
    _mm_pause();    /* tells the core it is a spin-wait: saves power, frees the sibling hyperthread */
#endif
}

int pwfsrec_fpenv_ok(void)
{
#if defined(__x86_64__)
    /* MXCSR: rounding control (bits 13-14) must be nearest, FTZ (15) and DAZ (6) clear */
    return (_mm_getcsr() & 0xE040u) == 0;
#else
    return fegetround() == FE_TONEAREST;
#endif
}

/* 2-party barrier: each part counts the barriers it has reached; it may pass barrier e once the
 * other has reached e too. Both parts run the same op sequence, so they stay in step. */
static void pwfsrec_barrier(pwfsrec_ctx *ctx, int part, int n_parts)
{
    if (n_parts < 2) return;
    volatile uint64_t *mine = part ? &ctx->epoch1 : &ctx->epoch0;
    volatile uint64_t *other = part ? &ctx->epoch0 : &ctx->epoch1;
    const uint64_t e = __atomic_load_n(mine, __ATOMIC_RELAXED) + 1;
    __atomic_store_n(mine, e, __ATOMIC_RELEASE);
    while (__atomic_load_n(other, __ATOMIC_ACQUIRE) < e) pwfsrec_cpu_relax();
}

const pwfsrec_program *pwfsrec_program_of(const pwfsrec_model *m, pwfsrec_path path)
{
    switch (path) {
    case PWFSREC_PATH_CNN: return &m->cnn;
    case PWFSREC_PATH_SLOPES: return &m->slopes;
    case PWFSREC_PATH_FRAME: return &m->frame;
    case PWFSREC_PATH_SLOPES_GC: return &m->slopes_gc;
    case PWFSREC_PATH_HYBRID: return &m->hybrid;
    case PWFSREC_PATH_HYBRID_GATED: return &m->hybrid_gated;
    }
    return NULL;
}

/* Section 3 validation of the whole frame (saturation or non-finite pixels, the frame's total). */
typedef struct {
    uint64_t total_u16;       /* raw frames: exact sum of all pixels */
    double total_f32;         /* float frames: the 8-lane f64 sum */
} frame_totals;

static pwfsrec_status frame_check(const pwfsrec_model *m, int kernels, const void *frame, int is_f32,
                                  frame_totals *t)
{
    const int32_t npx = m->frame_h * m->frame_w;
    if (!is_f32) {
        const uint16_t *f = (const uint16_t *)frame;
        return (kernels == PWFSREC_KERNELS_AVX512 || kernels == PWFSREC_KERNELS_AVX512_BF16)
                   ? pwfsrec_frame_check_u16_avx512(f, npx, m->saturation_adu, &t->total_u16)
             : kernels == PWFSREC_KERNELS_AVX2 ? pwfsrec_frame_check_u16_avx2(f, npx, m->saturation_adu, &t->total_u16)
             : pwfsrec_frame_check_u16(f, npx, m->saturation_adu, &t->total_u16);
    }
    return pwfsrec_frame_check_f32((const float *)frame, npx, &t->total_f32);
}

/* Sections 3 and 5: the flux check and the scale of one preprocessing op, after frame_check. */
static pwfsrec_status pre_scale(const pwfsrec_op *pre, const void *frame, int is_f32, const frame_totals *t,
                                float *scale)
{
    if (!is_f32) {
        if (pre->type == PWFSREC_OP_PRE_SLOPES) {
            uint64_t total = 0;
            const pwfsrec_status st = pwfsrec_slopes_sum_u16(pre, (const uint16_t *)frame, &total);
            if (st != PWFSREC_OK) return st;
            if (total == 0) return PWFSREC_E_NO_FLUX;
            *scale = (float)pre->u.pre.n_valid / (float)total;
        } else {
            *scale = pre->u.pre.scale / (float)t->total_u16;
        }
        return PWFSREC_OK;
    }
    double total = t->total_f32;
    if (pre->type == PWFSREC_OP_PRE_SLOPES) total = pwfsrec_lane_sum_f64((const float *)frame, pre->u.pre.valid,
                                                                          4 * pre->u.pre.n_valid);
    const float ftotal = (float)total;
    if (!isfinite(ftotal) || !(ftotal > 0.0f)) return PWFSREC_E_NO_FLUX;
    const float s = (pre->type == PWFSREC_OP_PRE_SLOPES) ? (float)pre->u.pre.n_valid / ftotal : pre->u.pre.scale / ftotal;
    if (!isfinite(s)) return PWFSREC_E_NO_FLUX;
    *scale = s;
    return PWFSREC_OK;
}

/* Validation of the frame for the ops [k0, k1) of a program: the frame checks, then the flux
 * check of every preprocessing op in the range in program order; the first failure is the status.
 * Every part computes the same verdict and the same scales independently (a few microseconds), so
 * no communication is needed before the first op. scales[j]: the j-th preprocessing op's. */
static pwfsrec_status frame_scales(const pwfsrec_ctx *ctx, const pwfsrec_program *prog, int32_t k0, int32_t k1,
                                   const void *frame, int is_f32, float scales[PWFSREC_MAX_PRE_OPS])
{
    frame_totals t = {0, 0.0};
    pwfsrec_status st = frame_check(ctx->model, ctx->kernels, frame, is_f32, &t);
    int j = 0;
    for (int32_t k = k0; st == PWFSREC_OK && k < k1; k++)
        if (prog->ops[k].type <= PWFSREC_OP_PRE_SLOPES && j < PWFSREC_MAX_PRE_OPS)
            st = pre_scale(&prog->ops[k], frame, is_f32, &t, &scales[j++]);
    return st;
}

/* The scale op k of a program runs with: a preprocessing op's own (scales[*j], the j-th
 * preprocessing op's, then j moves on), and for the ops after a PRE_SLOPES op that op's (the GAIN
 * op's flux bin is chosen by it: the frame's 1 / mean valid-pixel flux, as the slopes are scaled),
 * kept in *slopes_scale. Every part computes the same, so no communication. */
static float op_scale(const pwfsrec_op *op, const float scales[PWFSREC_MAX_PRE_OPS], int *j, float *slopes_scale)
{
    if (op->type <= PWFSREC_OP_PRE_SLOPES && *j < PWFSREC_MAX_PRE_OPS) {
        const float sc = scales[(*j)++];
        if (op->type == PWFSREC_OP_PRE_SLOPES) *slopes_scale = sc;
        return sc;
    }
    return *slopes_scale;
}

/* The dispatcher: ctx->kernels (fixed at init) picks the variant of each vectorised kernel;
 * AVX512_BF16 is the AVX-512 set but for the bf16 convs. */
#define PICK(k, name, ...)                                                                          \
    ((k) == PWFSREC_KERNELS_AVX512 ? name##_avx512(__VA_ARGS__)                                     \
     : (k) == PWFSREC_KERNELS_AVX2 ? name##_avx2(__VA_ARGS__) : name##_ref(__VA_ARGS__))

static pwfsrec_status run_op(const pwfsrec_ctx *ctx, const pwfsrec_op *op, const void *frame, int is_f32,
                             float scale, int part, int n_parts)
{
    float *ws = ctx->ws;
    const int k = ctx->kernels == PWFSREC_KERNELS_AVX512_BF16 ? PWFSREC_KERNELS_AVX512 : ctx->kernels;
    switch (op->type) {
    case PWFSREC_OP_PRE_CNN:
    case PWFSREC_OP_PRE_FRAME: {
        const pwfsrec_status st =
            is_f32 ? pwfsrec_preprocess_f32_ref(op, (const float *)frame, scale, ws + op->out, part, n_parts)
                   : PICK(k, pwfsrec_preprocess_u16, op, (const uint16_t *)frame, scale, ws + op->out, part, n_parts);
        /* the flux plane takes the same scale; its rows are split as the frame's, no barrier needed */
        if (st != PWFSREC_OK || op->type != PWFSREC_OP_PRE_CNN) return st;
        return pwfsrec_flux_plane_f32(op, scale, ws + op->out, part, n_parts);
    }
    case PWFSREC_OP_PRE_SLOPES:
        if (is_f32) return pwfsrec_slopes_f32_ref(op, (const float *)frame, scale, ws + op->out, part, n_parts);
        return PICK(k, pwfsrec_slopes_u16, op, (const uint16_t *)frame, scale, ws + op->out, part, n_parts);
    case PWFSREC_OP_CONV2D:
        if (op->u.conv.in_format == PWFSREC_T_F32)
            return PICK(k, pwfsrec_conv2d_f32, op, ws + op->in, ws + op->out, part, n_parts);
        if (ctx->kernels == PWFSREC_KERNELS_AVX512_BF16)
            return pwfsrec_conv2d_bf16_avx512bf16(op, ws + op->in, ws + op->out, part, n_parts);
        return PICK(k, pwfsrec_conv2d_bf16, op, ws + op->in, ws + op->out, part, n_parts);
    case PWFSREC_OP_RELU:
        return pwfsrec_relu_f32(op, ws + op->in, part, n_parts);
    case PWFSREC_OP_GATHER:
        return pwfsrec_gather_f32(op, ws + op->in, ws + op->out, part, n_parts);
    case PWFSREC_OP_GAIN:   /* scale: the PRE_SLOPES op's, the frame's 1 / mean valid-pixel ADU */
        return pwfsrec_gain_f32(op, ws + op->in, ws + op->out, scale, part, n_parts, NULL);
    case PWFSREC_OP_ADD:
        return pwfsrec_add_f32(op, ws + op->in, ws + op->u.add.in2, ws + op->out, part, n_parts);
    case PWFSREC_OP_GATE:   /* scale: as GAIN's */
        return pwfsrec_gate_f32(op, ws + op->in, ws + op->u.gate.in2, ws + op->out, scale, part, n_parts, NULL);
    case PWFSREC_OP_LINEAR:
        switch (op->u.linear.wtype) {
        case PWFSREC_W_F32:
            return PICK(k, pwfsrec_mvm_f32, op, ws + op->in, ws + op->out, part, n_parts);
        case PWFSREC_W_F16:
            return PICK(k, pwfsrec_mvm_f16, op, ws + op->in, ws + op->out, part, n_parts);
        case PWFSREC_W_BF16:
            return PICK(k, pwfsrec_mvm_bf16, op, ws + op->in, ws + op->out, part, n_parts);
        }
        return PWFSREC_E_MODEL;
    }
    return PWFSREC_E_MODEL;
}

pwfsrec_status pwfsrec_run_program(pwfsrec_ctx *ctx, pwfsrec_path path, const void *frame, int is_f32,
                                   float *modes, int part, int n_parts, int n_ops_limit)
{
    const pwfsrec_program *prog = pwfsrec_program_of(ctx->model, path);
    float scales[PWFSREC_MAX_PRE_OPS] = {0.0f, 0.0f};
    /* the whole program's preprocessing ops, also for a debug prefix: the same verdict as a call */
    pwfsrec_status st = frame_scales(ctx, prog, 0, prog->n_ops, frame, is_f32, scales);
    if (st != PWFSREC_OK) return st;          /* every part returns here alike: nothing touched */
    const int32_t n_ops = (n_ops_limit > 0 && n_ops_limit < prog->n_ops) ? n_ops_limit : prog->n_ops;
    pwfsrec_status op_st = PWFSREC_OK;
    int j = 0;
    float slopes_scale = 0.0f;
    for (int32_t k = 0; k < n_ops; k++) {
        const pwfsrec_op *op = &prog->ops[k];
        const float scale = op_scale(op, scales, &j, &slopes_scale);
        const pwfsrec_status s = run_op(ctx, op, frame, is_f32, scale, part, n_parts);
        if (s != PWFSREC_OK && op_st == PWFSREC_OK) op_st = s;   /* keep the barrier count equal */
        pwfsrec_barrier(ctx, part, n_parts);
    }
    if (op_st != PWFSREC_OK || modes == NULL) return op_st;
    const float *out = ctx->ws + prog->out;
    unsigned bad = 0;
    for (int32_t i = 0; i < prog->n_out; i++) bad |= (unsigned)!isfinite(out[i]);
    if (!bad) {
        int32_t i0, i1;
        pwfsrec_share(prog->n_out, part, n_parts, &i0, &i1);
        memcpy(modes + i0, out + i0, (size_t)(i1 - i0) * sizeof *modes);
    }
    /* both parts are done with the workspace before either returns (the next frame may start) */
    pwfsrec_barrier(ctx, part, n_parts);
    return bad ? PWFSREC_E_NONFINITE_OUTPUT : PWFSREC_OK;
}

static pwfsrec_status check_call(pwfsrec_ctx *ctx, const pwfsrec_model *model, pwfsrec_path path,
                                 const void *frame, const float *modes)
{
    if (ctx == NULL || model == NULL || frame == NULL || modes == NULL) return PWFSREC_E_NULL;
    if (ctx->magic != PWFSREC_MAGIC) return PWFSREC_E_NOT_INIT;
    if (ctx->model != model) return PWFSREC_E_MODEL;
    const pwfsrec_program *prog = pwfsrec_program_of(model, path);
    if (prog == NULL) return PWFSREC_E_ARG;
    if (prog->n_ops == 0) return PWFSREC_E_PATH;
    if (!pwfsrec_fpenv_ok()) return PWFSREC_E_FPENV;
    return PWFSREC_OK;
}

static pwfsrec_status reconstruct(pwfsrec_ctx *ctx, const pwfsrec_model *model, pwfsrec_path path,
                                  const void *frame, int is_f32, float *modes)
{
    pwfsrec_status st = check_call(ctx, model, path, frame, modes);
    if (st != PWFSREC_OK) return st;
    if (ctx->threads == 1) return pwfsrec_run_program(ctx, path, frame, is_f32, modes, 0, 1, 0);
    if (!ctx->have_worker) return PWFSREC_E_ARG;          /* threads = 2 without worker: use run_part */
    /* publish the job (plain stores, then a release of job_seq), do part 0, wait for part 1 */
    ctx->job_path = (int)path;
    ctx->job_is_f32 = is_f32;
    ctx->job_frame = frame;
    ctx->job_modes = modes;
    const uint64_t seq = ctx->job_seq + 1;
    __atomic_store_n(&ctx->job_seq, seq, __ATOMIC_RELEASE);
    st = pwfsrec_run_program(ctx, path, frame, is_f32, modes, 0, 2, 0);
    while (__atomic_load_n(&ctx->done_seq, __ATOMIC_ACQUIRE) != seq) pwfsrec_cpu_relax();
    return (ctx->done_status == (int)st) ? st : PWFSREC_E_INTERNAL;
}

pwfsrec_status pwfsrec_reconstruct(pwfsrec_ctx *ctx, const pwfsrec_model *model, pwfsrec_path path,
                                   const uint16_t *frame, float *modes)
{
    return reconstruct(ctx, model, path, frame, 0, modes);
}

pwfsrec_status pwfsrec_reconstruct_f32(pwfsrec_ctx *ctx, const pwfsrec_model *model, pwfsrec_path path,
                                       const float *frame, float *modes)
{
    return reconstruct(ctx, model, path, frame, 1, modes);
}

pwfsrec_status pwfsrec_run_part(pwfsrec_ctx *ctx, const pwfsrec_model *model, pwfsrec_path path,
                                const void *frame, int frame_is_f32, float *modes, int part)
{
    pwfsrec_status st = check_call(ctx, model, path, frame, modes);
    if (st != PWFSREC_OK) return st;
    if (part < 0 || part >= ctx->threads || ctx->have_worker) return PWFSREC_E_ARG;
    return pwfsrec_run_program(ctx, path, frame, frame_is_f32 != 0, modes, part, ctx->threads, 0);
}

int pwfsrec_n_modes(const pwfsrec_model *model, pwfsrec_path path)
{
    const pwfsrec_program *p = model ? pwfsrec_program_of(model, path) : NULL;
    return (p && p->n_ops) ? p->n_out : 0;
}

const float *pwfsrec_debug_run(pwfsrec_ctx *ctx, const pwfsrec_model *model, pwfsrec_path path,
                               const uint16_t *frame, int n_ops, pwfsrec_status *st)
{
    float dummy = 0.0f;
    pwfsrec_status s = check_call(ctx, model, path, frame, &dummy);
    const pwfsrec_program *prog = (s == PWFSREC_OK) ? pwfsrec_program_of(model, path) : NULL;
    if (s == PWFSREC_OK && (n_ops < 1 || n_ops > prog->n_ops || ctx->have_worker)) s = PWFSREC_E_ARG;
    if (s == PWFSREC_OK) s = pwfsrec_run_program(ctx, path, frame, 0, NULL, 0, 1, n_ops);
    if (st) *st = s;
    return (s == PWFSREC_OK) ? ctx->ws + prog->ops[n_ops - 1].out : NULL;
}

const float *pwfsrec_debug_run_ops(pwfsrec_ctx *ctx, const pwfsrec_model *model, pwfsrec_path path,
                                   const uint16_t *frame, int op_begin, int op_end, pwfsrec_status *st)
{
    if (op_begin == 0) return pwfsrec_debug_run(ctx, model, path, frame, op_end, st);
    float dummy = 0.0f;
    pwfsrec_status s = check_call(ctx, model, path, frame, &dummy);
    const pwfsrec_program *prog = (s == PWFSREC_OK) ? pwfsrec_program_of(model, path) : NULL;
    if (s == PWFSREC_OK && (op_begin < 0 || op_end <= op_begin || op_end > prog->n_ops || ctx->have_worker))
        s = PWFSREC_E_ARG;
    /* only preprocessing ops and a flux-binned GAIN or GATE read the frame's scales: a range holding
     * a preprocessing op (the hybrid's PRE_CNN) validates the frame for it first, as a call does; one
     * holding a flux-binned GAIN or GATE takes the scales from the program's first op on (its
     * PRE_SLOPES comes before it), computed, not run */
    float scales[PWFSREC_MAX_PRE_OPS] = {0.0f, 0.0f};
    int n_pre = 0, k_first = op_begin;
    for (int k = op_begin; s == PWFSREC_OK && k < op_end; k++) {
        const pwfsrec_op *op = &prog->ops[k];
        n_pre += op->type <= PWFSREC_OP_PRE_SLOPES;
        if ((op->type == PWFSREC_OP_GAIN && op->u.gain.n_flux_bins > 1) ||
            (op->type == PWFSREC_OP_GATE && op->u.gate.n_flux_bins > 1))
            k_first = 0;
    }
    if (s == PWFSREC_OK && (n_pre || k_first < op_begin)) s = frame_scales(ctx, prog, k_first, op_end, frame, 0, scales);
    float slopes_scale = 0.0f;
    for (int k = k_first, j = 0; s == PWFSREC_OK && k < op_end; k++) {
        const pwfsrec_op *op = &prog->ops[k];
        const float scale = op_scale(op, scales, &j, &slopes_scale);
        if (k >= op_begin) s = run_op(ctx, op, frame, 0, scale, 0, 1);
    }
    if (st) *st = s;
    return (s == PWFSREC_OK) ? ctx->ws + prog->ops[op_end - 1].out : NULL;
}
