/* The POSIX layer of libpwfsrec (pwfsrec_platform.h): the convenience worker thread that runs part 1
 * of every call, CPU pinning, mlockall and SCHED_FIFO. Linux-specific real-time set-up, not
 * real-time itself; the hot path (pwfsrec_run.c) only publishes jobs to the worker through atomics. */
#define _GNU_SOURCE 1       /* pthread_setaffinity_np, CPU_SET */
#include <pthread.h>
#include <sched.h>
#include <string.h>
#include <sys/mman.h>
#include <unistd.h>
#if defined(__x86_64__)
#include <xmmintrin.h>
#endif

#include "pwfsrec_internal.h"
#include "pwfsrec_platform.h"

/* the core keeps the handle in opaque storage so that pwfsrec.h needs no pthread.h */
typedef char pwfsrec_worker_slot_fits[sizeof(pthread_t) <= sizeof(((pwfsrec_ctx *)0)->worker.bytes) ? 1 : -1];

static void set_handle(pwfsrec_ctx *ctx, pthread_t t) { memcpy(ctx->worker.bytes, &t, sizeof t); }
static pthread_t handle(const pwfsrec_ctx *ctx)
{
    pthread_t t;
    memcpy(&t, ctx->worker.bytes, sizeof t);
    return t;
}

static void *worker_main(void *arg)
{
    pwfsrec_ctx *ctx = (pwfsrec_ctx *)arg;
#if defined(__x86_64__)
    _mm_setcsr(0x1F80u);    /* our own thread: default MXCSR (nearest, no FTZ/DAZ, exceptions masked) */
#endif
    uint64_t seen = 0;
    for (;;) {
        uint64_t seq;
        unsigned spins = 0;
        while ((seq = __atomic_load_n(&ctx->job_seq, __ATOMIC_ACQUIRE)) == seen) {
            pwfsrec_cpu_relax();
            /* idle policy only between frames, never inside one: ~2^14 pauses is ~50-100 us */
            if (ctx->idle == PWFSREC_IDLE_YIELD && ++spins > (1u << 14)) { sched_yield(); spins = 0; }
        }
        seen = seq;
        if (ctx->job_quit) break;
        const pwfsrec_status st = pwfsrec_run_program(ctx, (pwfsrec_path)ctx->job_path, ctx->job_frame,
                                                      ctx->job_is_f32, ctx->job_modes, 1, 2, 0);
        ctx->done_status = (int)st;
        __atomic_store_n(&ctx->done_seq, seq, __ATOMIC_RELEASE);
    }
    return NULL;
}

static void pin(pthread_t t, int cpu, unsigned *info, unsigned bit)
{
    if (cpu < 0) return;
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(cpu, &set);
    if (pthread_setaffinity_np(t, sizeof set, &set) == 0) *info |= bit;
}

pwfsrec_status pwfsrec_platform_start(pwfsrec_ctx *ctx, const pwfsrec_options *o)
{
    if (o->lock_memory && mlockall(MCL_CURRENT | MCL_FUTURE) == 0) ctx->info |= PWFSREC_INFO_MEMORY_LOCKED;
    pin(pthread_self(), o->caller_cpu, &ctx->info, 0);
    if (o->threads == 2 && o->start_worker) {
        pthread_t t;
        if (pthread_create(&t, NULL, worker_main, ctx) != 0) return PWFSREC_E_THREAD;
        set_handle(ctx, t);
        ctx->have_worker = 1;
        if (o->worker_cpu >= 0 && o->worker_cpu < (int)sysconf(_SC_NPROCESSORS_ONLN))
            pin(t, o->worker_cpu, &ctx->info, PWFSREC_INFO_WORKER_PINNED);
        if (o->sched_fifo > 0) {
            struct sched_param sp;
            memset(&sp, 0, sizeof sp);
            sp.sched_priority = o->sched_fifo;
            if (pthread_setschedparam(t, SCHED_FIFO, &sp) == 0) ctx->info |= PWFSREC_INFO_SCHED_FIFO;
        }
    }
    return PWFSREC_OK;
}

void pwfsrec_platform_stop(pwfsrec_ctx *ctx)
{
    ctx->job_quit = 1;
    __atomic_store_n(&ctx->job_seq, ctx->job_seq + 1, __ATOMIC_RELEASE);
    pthread_join(handle(ctx), NULL);
}
