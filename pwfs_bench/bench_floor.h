/* bench_floor.h: the hardware floors the kernels are compared with (pwfs_bench/README.md). */
#ifndef PWFS_BENCH_FLOOR_H
#define PWFS_BENCH_FLOOR_H

#include <stddef.h>

typedef struct {
    size_t bytes;            /* bytes read per pass (the buffer, rounded up to 1 KiB) */
    int threads;
    int mode;                /* 0: one sequential stream per thread, 1: 8 interleaved streams per thread */
    long passes;
    double min_ns, median_ns, p99_ns, max_ns;
} bench_bw_result;

/* A plain read loop (the widest loads of bench_floor_isa(), xor into 8 accumulators) over one buffer of `bytes`, split in
 * halves between two threads pinned to CPUs 0 and 1 (threads == 2) or read by one thread on CPU 0;
 * each thread's part read as one sequential stream (mode 0) or as 8 interleaved ones (mode 1).
 * Passes are repeated for `seconds` (after 5 warm-up passes); each pass is timed from the release of
 * both threads to the last one's finish. 0 on success. */
int bench_floor_bw(size_t bytes, int threads, int mode, double seconds, bench_bw_result *r);

typedef struct {
    int cpu;                 /* -1: both CPUs at once (sum) */
    long reps;
    double best_gflops, median_gflops;
} bench_fma_result;

/* Single-precision FMA throughput in the widest set of bench_floor_isa(): 16 independent zmm
 * accumulators (AVX-512) or 12 ymm ones (AVX2 + FMA), vfmadd231ps, on `cpu` (or, cpu == -1, on CPUs 0
 * and 1 concurrently, GFLOP/s summed). 0 on success; -1 on a CPU with neither. */
int bench_floor_fma(int cpu, double seconds, bench_fma_result *r);

/* The same with VDPBF16PS (4 FLOPs per lane per instruction): the peak of the bf16 convs' kernel.
 * -1 on a CPU without AVX512_BF16. */
int bench_floor_dpbf16(int cpu, double seconds, bench_fma_result *r);

/* "avx512" or "avx2": the instruction set both floors use on this CPU (the widest the runtime's
 * kernels use, so each kernel is compared with a loop of its own width); NULL when neither runs. */
const char *bench_floor_isa(void);

#endif
