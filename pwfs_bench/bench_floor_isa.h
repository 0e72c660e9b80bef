/* bench_floor_isa.h: the inner loops of the floors, one file per instruction set (bench_floor_avx512.c,
 * bench_floor_avx2.c), so that bench_floor.c itself needs no ISA flags and picks the widest set the
 * CPU runs. Internal to the bench. */
#ifndef PWFS_BENCH_FLOOR_ISA_H
#define PWFS_BENCH_FLOOR_ISA_H

#include <stddef.h>
#include <stdint.h>

/* XOR of every 64-byte line of p[0, n) (n a multiple of 512, p 64-byte aligned): mode 0 one sequential
 * stream, mode 1 eight interleaved streams over n/8-byte sub-ranges. The result only defeats the
 * optimiser. */
uint64_t bench_read_avx512(int mode, const unsigned char *p, size_t n);
uint64_t bench_read_avx2(int mode, const unsigned char *p, size_t n);

/* `iters` rounds of independent single-precision FMAs into registers; returns the FLOPs done (2 per
 * lane per FMA) and stores a reduction of the accumulators in *sink. */
double bench_fma_avx512(long iters, float *sink);
double bench_fma_avx2(long iters, float *sink);
/* `iters` rounds of independent VDPBF16PS (AVX512_BF16 only); returns the FLOPs done (4 per lane per
 * instruction: two multiply-adds) and stores a reduction in *sink. */
double bench_dpbf16_avx512bf16(long iters, float *sink);

#endif
