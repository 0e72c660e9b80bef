/* bench_util.h: what the bench drivers share (not part of the library): a monotonic ns clock, thread
 * pinning, /proc/stat steal counters, argument and output helpers. */
#ifndef PWFS_BENCH_UTIL_H
#define PWFS_BENCH_UTIL_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

#define BENCH_MAX_CPUS 64

/* CLOCK_MONOTONIC in ns (vDSO: no system call with the tsc clocksource). */
uint64_t bench_now_ns(void);
/* Pins the calling thread to one CPU; 0 on success. */
int bench_pin_self(int cpu);
/* SCHED_FIFO at `prio` for the calling thread; 0 on success (needs CAP_SYS_NICE). */
int bench_fifo_self(int prio);

/* Jiffies from /proc/stat: index 0 the "cpu" line (all CPUs), 1 + k the line of cpu k. */
typedef struct {
    int n;                                   /* lines read, 1 + number of CPUs */
    uint64_t total[BENCH_MAX_CPUS + 1];      /* user+nice+system+idle+iowait+irq+softirq+steal */
    uint64_t steal[BENCH_MAX_CPUS + 1];
} bench_stat;
int bench_read_stat(bench_stat *s);
/* {"all": {"steal_ticks": .., "total_ticks": .., "steal_pct": ..}, "cpu0": {...}, ...} */
void bench_print_steal(FILE *f, const bench_stat *a, const bench_stat *b);

/* Process resource usage deltas (faults, context switches) as a JSON object body. */
typedef struct { long minflt, majflt, nvcsw, nivcsw; } bench_rusage;
void bench_get_rusage(bench_rusage *r);
/* The process's involuntary context switches so far (getrusage(RUSAGE_SELF): every thread). Read
 * before and after each call, outside its timed window, it says which calls were preempted. */
long bench_nivcsw(void);
/* 1 when the count moved since *cs (which it then updates), else 0: one call's preemption flag. */
int bench_preempted_since(long *cs);
void bench_print_rusage(FILE *f, const bench_rusage *a, const bench_rusage *b);

/* Nearest-rank percentile of a sorted array: v[ceil(q n) - 1]. */
uint64_t bench_pct(const uint64_t *sorted, size_t n, double q);
void bench_sort_u64(uint64_t *v, size_t n);
/* Writes n little-endian uint64 (the x86-64 native order); 0 on success. */
int bench_write_u64(const char *path, const uint64_t *v, size_t n);
/* Writes n bytes (one 0/1 flag per call); 0 on success. */
int bench_write_u8(const char *path, const unsigned char *v, size_t n);

/* Reads every page of [p, p + bytes) once (prefault). */
void bench_touch(const void *p, size_t bytes);

#endif
