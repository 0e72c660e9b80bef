/* Example RTC loop linking the installed library (pkg-config pwfsrec):
 *     cc -std=c99 -O2 examples/rtc_loop.c $(pkg-config --cflags --libs --static pwfsrec) -o rtc_loop
 * A real RTC would take frames from its camera driver; here they are synthetic, a fresh one per
 * iteration. Everything is static: no allocation anywhere, the context sized at compile time. */
#include <stdio.h>
#include <time.h>

#include "pwfsnet.h"

static pwfsnet_ctx ctx;                           /* PWFSNET_CTX_BYTES of state, nothing else */
static uint16_t frames[4][PWFSNET_FRAME_PIXELS];
static float modes_nm[PWFSNET_N_MODES_CNN];

int main(void)
{
    pwfsrec_options opt;
    pwfsrec_options_default(&opt);               /* 2 threads, worker pinned to CPU 1, spin idle */
    opt.idle = PWFSREC_IDLE_YIELD;               /* polite on a shared machine; an RTC keeps SPIN */
    opt.lock_memory = 1;                         /* mlockall where permitted (CAP_IPC_LOCK / ulimit -l) */
    pwfsrec_status st = pwfsnet_init(&ctx, &opt);
    if (st != PWFSREC_OK) { fprintf(stderr, "rtc_loop: init: %s\n", pwfsrec_status_string(st)); return 2; }
    unsigned seed = 1;
    for (int f = 0; f < 4; f++)
        for (int p = 0; p < PWFSNET_FRAME_PIXELS; p++) {
            seed = seed * 1103515245u + 12345u;
            frames[f][p] = (uint16_t)(100 + (seed >> 24));
        }
    double worst_us = 0;
    for (int i = 0; i < 1000; i++) {
        struct timespec t0, t1;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        st = pwfsnet_reconstruct(&ctx, frames[i % 4], modes_nm);   /* the real-time call */
        clock_gettime(CLOCK_MONOTONIC, &t1);
        if (st != PWFSREC_OK) { fprintf(stderr, "rtc_loop: frame %d: %s\n", i, pwfsrec_status_string(st)); break; }
        const double us = (double)(t1.tv_sec - t0.tv_sec) * 1e6 + (double)(t1.tv_nsec - t0.tv_nsec) * 1e-3;
        if (i >= 10 && us > worst_us) worst_us = us;
    }
    /* which kernel set AUTO picked: the bits are the same for every set, the speed is not */
    const unsigned info = ctx.core.info;
    const char *set = (info & PWFSREC_INFO_AVX512_BF16) ? "avx512bf16" : (info & PWFSREC_INFO_AVX512) ? "avx512"
                    : (info & PWFSREC_INFO_AVX2) ? "avx2" : "ref";
    printf("rtc_loop: model %s (%s), kernels %s, mode 0 = %.4f nm, worst %.1f us over 990 frames\n",
           pwfsnet_model.name, pwfsnet_model.options, set, (double)modes_nm[0], worst_us);
    pwfsnet_shutdown(&ctx);
    return st == PWFSREC_OK ? 0 : 1;
}
