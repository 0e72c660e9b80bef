/* pwfsrec.h: allocation-free PWFS wavefront reconstruction runtime (C99).
 *
 * A generated model (build/generated/<prefix>.h) provides a const pwfsrec_model and a context type
 * <prefix>_ctx of known size. Typical use, all storage static:
 *
 *     static pwfsnet_ctx ctx;
 *     pwfsrec_options opt; pwfsrec_options_default(&opt);
 *     if (pwfsnet_init(&ctx, &opt) != PWFSREC_OK) ...          // once: validates, starts the worker
 *     st = pwfsnet_reconstruct(&ctx, frame_u16, modes_nm);      // per frame: no allocation, no syscall
 *     pwfsnet_shutdown(&ctx);
 *
 * Arithmetic: docs/arithmetic.md (bit-exact across kernels, thread counts, compilers).
 * Threads: with threads == 2, init starts one worker pinned to `worker_cpu`; each call splits every
 * layer's outputs between the caller and the worker, which meet at a spin barrier between layers.
 * With start_worker == 0 the integrator's own two threads call pwfsrec_run_part with part 0 and 1.
 *
 * This header and the core are plain C99 (no POSIX header, type or call), so an integrator with
 * threads of its own links the core alone (libpwfsrec_c99.a) and calls pwfsrec_run_part from them.
 * The worker, CPU pinning, mlockall and SCHED_FIFO are the POSIX layer's (src/pwfsrec_posix.c, in
 * libpwfsrec.a and libpwfsrec_core.a); without it, init refuses start_worker with threads == 2
 * (PWFSREC_E_THREAD) and does not pin or lock (the PWFSREC_INFO_* bits stay clear). */
#ifndef PWFSREC_H
#define PWFSREC_H

#include <stddef.h>
#include <stdint.h>

#include "pwfsrec_model.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef enum {
    PWFSREC_OK = 0,
    PWFSREC_E_NULL = 1,              /* a required pointer is NULL */
    PWFSREC_E_NOT_INIT = 2,          /* context not initialised (or already shut down) */
    PWFSREC_E_MODEL = 3,             /* context initialised for another model, or a bad descriptor */
    PWFSREC_E_CTX_SIZE = 4,          /* context storage smaller than the model needs */
    PWFSREC_E_ARG = 5,               /* an option or argument is out of range */
    PWFSREC_E_PATH = 6,              /* this model was generated without that path (no calibration;
                                      * slopes_gc: no linear_base; hybrid: no residual network;
                                      * hybrid_gated: no --gate-rss-nm) */
    PWFSREC_E_CPU = 7,               /* the requested kernel variant needs an ISA this CPU lacks */
    PWFSREC_E_THREAD = 8,            /* the worker thread could not be started (or the library
                                      * has no POSIX layer: use start_worker = 0 and run_part) */
    PWFSREC_E_FPENV = 9,             /* rounding mode not nearest, or FTZ/DAZ set on this thread */
    PWFSREC_E_SATURATED = 10,        /* a pixel >= the saturation level */
    PWFSREC_E_NO_FLUX = 11,          /* total flux 0 (or not positive and finite for float frames) */
    PWFSREC_E_NONFINITE_INPUT = 12,  /* NaN or Inf in a float frame */
    PWFSREC_E_NONFINITE_OUTPUT = 13, /* a mode came out NaN/Inf; nothing written */
    PWFSREC_E_INTERNAL = 14          /* the two parts disagreed: a bug, please report */
} pwfsrec_status;

/* One line, no newline, static storage; "unknown status" for values outside the enum. */
const char *pwfsrec_status_string(pwfsrec_status st);

/* CNN: the network's output. SLOPES, FRAME: the linear reconstructors. SLOPES_GC: the slopes
 * reconstructor's first n modes with the gain-scheduled modal gains (GAIN op). HYBRID: SLOPES_GC
 * plus the network's output, for a network trained to predict the residual of that estimate.
 * HYBRID_GATED: the slopes estimate of those modes while its RSS is below the generator's lower
 * threshold, the hybrid's above the upper one, a blend between (GATE op): the closed-loop path. */
typedef enum {
    PWFSREC_PATH_CNN = 0, PWFSREC_PATH_SLOPES = 1, PWFSREC_PATH_FRAME = 2, PWFSREC_PATH_SLOPES_GC = 3,
    PWFSREC_PATH_HYBRID = 4, PWFSREC_PATH_HYBRID_GATED = 5
} pwfsrec_path;
#define PWFSREC_N_PATHS 6
/* AUTO: AVX512_BF16 where the CPU has it, else AVX-512, else AVX2 (+FMA, F16C), else the portable
 * reference. AVX512_BF16 is the AVX-512 set with the bf16 convs (a model generated with
 * --conv-precision bf16) on VDPBF16PS; the other SIMD sets run those convs as FMAs under FTZ+DAZ.
 * A forced variant the CPU lacks makes init return PWFSREC_E_CPU. Every variant gives the same bits. */
typedef enum {
    PWFSREC_KERNELS_AUTO = 0, PWFSREC_KERNELS_REF = 1, PWFSREC_KERNELS_AVX512 = 2, PWFSREC_KERNELS_AVX2 = 3,
    PWFSREC_KERNELS_AVX512_BF16 = 4
} pwfsrec_kernels;
/* What the worker does between frames: SPIN is the RTC choice (lowest wake-up latency, burns the
 * core); YIELD spins ~50 us then calls sched_yield() (shared machines, tests). */
typedef enum { PWFSREC_IDLE_SPIN = 0, PWFSREC_IDLE_YIELD = 1 } pwfsrec_idle;

typedef struct {
    int threads;          /* 1 or 2 */
    int start_worker;     /* 1: init starts the worker (threads == 2; POSIX layer); 0: the caller's
                           * threads run both parts (pwfsrec_run_part) */
    int worker_cpu;       /* CPU the worker is pinned to; -1: no pinning. Default 1 */
    int caller_cpu;       /* pin the calling thread at init; -1 (default): leave it */
    int kernels;          /* pwfsrec_kernels */
    int idle;             /* pwfsrec_idle */
    int lock_memory;      /* 1: mlockall(MCL_CURRENT | MCL_FUTURE) where permitted (default 0) */
    int sched_fifo;       /* > 0: SCHED_FIFO priority for the worker where permitted (default 0) */
} pwfsrec_options;

void pwfsrec_options_default(pwfsrec_options *opt);

/* Per-context state. Members are private; it is public only so that <prefix>_ctx can embed it
 * and callers can place contexts in static storage. Fields written by one thread and read by the
 * other are 64+ bytes apart so the two cores never share a cache line for them. */
typedef struct pwfsrec_ctx {
    uint64_t magic;
    const pwfsrec_model *model;
    float *ws;                         /* workspace base, 64-byte aligned, inside this context */
    int threads, kernels, idle, have_worker;
    unsigned info;                     /* PWFSREC_INFO_* bits: what init managed to set up */
    /* the worker's thread handle, kept by the POSIX layer (a pthread_t inside), so that this header
     * names no POSIX type; the union aligns it for any handle type */
    union { void *align_p; uint64_t align_u; unsigned char bytes[32]; } worker;
    unsigned char pad0[64];
    volatile uint64_t epoch0;          /* barrier epoch of part 0 (written by part 0 only) */
    unsigned char pad1[64];
    volatile uint64_t epoch1;          /* barrier epoch of part 1 */
    unsigned char pad2[64];
    /* job mailbox: written by the caller before job_seq is published (release) */
    int job_path, job_is_f32, job_quit;
    const void *job_frame;
    float *job_modes;
    volatile uint64_t job_seq;
    unsigned char pad3[64];
    volatile uint64_t done_seq;
    int done_status;
    unsigned char pad4[64];
} pwfsrec_ctx;

#define PWFSREC_INFO_WORKER_PINNED 1u
#define PWFSREC_INFO_MEMORY_LOCKED 2u
#define PWFSREC_INFO_SCHED_FIFO 4u
#define PWFSREC_INFO_AVX512 8u
#define PWFSREC_INFO_AVX2 16u
#define PWFSREC_INFO_AVX512_BF16 32u   /* with PWFSREC_INFO_AVX512: the bf16 convs on VDPBF16PS */

/* Bytes of context storage a model needs (what <prefix>_CTX_BYTES states at compile time). */
size_t pwfsrec_ctx_bytes(const pwfsrec_model *model);

/* Checks the descriptor and ctx_bytes, zeroes the workspace, prefaults the weights, selects the
 * kernels; then the POSIX layer, where linked, optionally locks memory, pins the caller and starts
 * the worker. Not real-time. */
pwfsrec_status pwfsrec_init(pwfsrec_ctx *ctx, size_t ctx_bytes, const pwfsrec_model *model,
                            const pwfsrec_options *opt);

/* One frame -> modes (nm). frame: uint16 [frame_h * frame_w] row-major; modes: [n_out of the path].
 * Real-time: no allocation, no system call, no lock. On error nothing is written to modes.
 * threads == 2 needs the worker (PWFSREC_E_ARG without one: call pwfsrec_run_part instead). */
pwfsrec_status pwfsrec_reconstruct(pwfsrec_ctx *ctx, const pwfsrec_model *model, pwfsrec_path path,
                                   const uint16_t *frame, float *modes);
/* The same for a float frame (e.g. dark-subtracted), docs/arithmetic.md section 3. */
pwfsrec_status pwfsrec_reconstruct_f32(pwfsrec_ctx *ctx, const pwfsrec_model *model, pwfsrec_path path,
                                       const float *frame, float *modes);
/* Modes written by `path` (0 when the path was not generated). */
int pwfsrec_n_modes(const pwfsrec_model *model, pwfsrec_path path);

/* Per-part entry for an integrator's own threads (ctx initialised with threads = 2,
 * start_worker = 0): two threads call it concurrently, one with part 0 and one with part 1, with
 * the same arguments. Each returns the frame's status. With threads == 1, part must be 0. The core
 * alone provides it: no POSIX layer needed. Each thread may go on to its next frame as soon as its
 * call returns; the parts stay in step by themselves (they meet after every layer, and again before
 * returning, by when both shares of modes are written). */
pwfsrec_status pwfsrec_run_part(pwfsrec_ctx *ctx, const pwfsrec_model *model, pwfsrec_path path,
                                const void *frame, int frame_is_f32, float *modes, int part);

/* Layer-by-layer debugging (single thread, not real-time): runs the first n_ops ops of the path
 * and returns a pointer to the last op's output in the workspace (NULL on error). The frame is
 * validated (every preprocessing op of the path) before any op runs, as in a real call. */
const float *pwfsrec_debug_run(pwfsrec_ctx *ctx, const pwfsrec_model *model, pwfsrec_path path,
                               const uint16_t *frame, int n_ops, pwfsrec_status *st);
/* The same, for ops [op_begin, op_end) only: op_begin = 0 validates and preprocesses the frame;
 * op_begin > 0 continues from the workspace as the previous call left it (after ops 0 .. op_begin-1
 * of the same path and frame; the frame is then read only by a preprocessing op inside the range,
 * the hybrid's PRE_CNN, which validates it again). Lets a profiler time op by op in sequence.
 * Single thread, not real-time; returns the last op's output or NULL on error. */
const float *pwfsrec_debug_run_ops(pwfsrec_ctx *ctx, const pwfsrec_model *model, pwfsrec_path path,
                                   const uint16_t *frame, int op_begin, int op_end, pwfsrec_status *st);

/* Stops and joins the worker (if any); the context must be initialised again before use. */
pwfsrec_status pwfsrec_shutdown(pwfsrec_ctx *ctx);

#ifdef __cplusplus
}
#endif
#endif
