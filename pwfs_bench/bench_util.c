/* bench_util.c: see bench_util.h. */
#define _GNU_SOURCE 1
#include "bench_util.h"

#include <pthread.h>
#include <sched.h>
#include <stdlib.h>
#include <string.h>
#include <sys/resource.h>
#include <time.h>

uint64_t bench_now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (uint64_t)t.tv_sec * 1000000000u + (uint64_t)t.tv_nsec;
}

int bench_pin_self(int cpu)
{
    if (cpu < 0) return -1;
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(cpu, &set);
    return pthread_setaffinity_np(pthread_self(), sizeof set, &set) == 0 ? 0 : -1;
}

int bench_fifo_self(int prio)
{
    if (prio <= 0) return -1;
    struct sched_param sp;
    memset(&sp, 0, sizeof sp);
    sp.sched_priority = prio;
    return pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp) == 0 ? 0 : -1;
}

int bench_read_stat(bench_stat *s)
{
    memset(s, 0, sizeof *s);
    FILE *f = fopen("/proc/stat", "r");
    if (!f) return -1;
    char line[512];
    while (fgets(line, sizeof line, f) && s->n < BENCH_MAX_CPUS + 1) {
        if (strncmp(line, "cpu", 3) != 0) break;
        unsigned long long v[8] = {0};
        char name[32];
        if (sscanf(line, "%31s %llu %llu %llu %llu %llu %llu %llu %llu", name, &v[0], &v[1], &v[2], &v[3], &v[4],
                   &v[5], &v[6], &v[7]) < 5)
            break;
        uint64_t tot = 0;
        for (int k = 0; k < 8; k++) tot += v[k];
        s->total[s->n] = tot;
        s->steal[s->n] = v[7];
        s->n++;
    }
    fclose(f);
    return s->n > 0 ? 0 : -1;
}

void bench_print_steal(FILE *f, const bench_stat *a, const bench_stat *b)
{
    fprintf(f, "{");
    const int n = a->n < b->n ? a->n : b->n;
    for (int i = 0; i < n; i++) {
        const uint64_t st = b->steal[i] - a->steal[i], tot = b->total[i] - a->total[i];
        char name[16];
        if (i == 0) snprintf(name, sizeof name, "all");
        else snprintf(name, sizeof name, "cpu%d", i - 1);
        fprintf(f, "%s\"%s\": {\"steal_ticks\": %llu, \"total_ticks\": %llu, \"steal_pct\": %.3f}", i ? ", " : "",
                name, (unsigned long long)st, (unsigned long long)tot, tot ? 100.0 * (double)st / (double)tot : 0.0);
    }
    fprintf(f, "}");
}

void bench_get_rusage(bench_rusage *r)
{
    struct rusage u;
    memset(&u, 0, sizeof u);
    getrusage(RUSAGE_SELF, &u);
    r->minflt = u.ru_minflt;
    r->majflt = u.ru_majflt;
    r->nvcsw = u.ru_nvcsw;
    r->nivcsw = u.ru_nivcsw;
}

long bench_nivcsw(void)
{
    struct rusage u;
    memset(&u, 0, sizeof u);
    getrusage(RUSAGE_SELF, &u);
    return u.ru_nivcsw;
}

int bench_preempted_since(long *cs)
{
    const long now = bench_nivcsw();
    const int moved = now != *cs;
    *cs = now;
    return moved;
}

void bench_print_rusage(FILE *f, const bench_rusage *a, const bench_rusage *b)
{
    fprintf(f, "{\"minor_faults\": %ld, \"major_faults\": %ld, \"voluntary_ctxsw\": %ld, \"involuntary_ctxsw\": %ld}",
            b->minflt - a->minflt, b->majflt - a->majflt, b->nvcsw - a->nvcsw, b->nivcsw - a->nivcsw);
}

uint64_t bench_pct(const uint64_t *sorted, size_t n, double q)
{
    if (n == 0) return 0;
    double r = q * (double)n;
    size_t k = (size_t)r;
    if ((double)k < r) k++;          /* ceil */
    if (k < 1) k = 1;
    if (k > n) k = n;
    return sorted[k - 1];
}

static int cmp_u64(const void *a, const void *b)
{
    const uint64_t x = *(const uint64_t *)a, y = *(const uint64_t *)b;
    return (x > y) - (x < y);
}

void bench_sort_u64(uint64_t *v, size_t n) { qsort(v, n, sizeof *v, cmp_u64); }

int bench_write_u64(const char *path, const uint64_t *v, size_t n)
{
    FILE *f = fopen(path, "wb");
    if (!f) return -1;
    const int ok = fwrite(v, sizeof *v, n, f) == n;
    return (fclose(f) == 0 && ok) ? 0 : -1;
}

int bench_write_u8(const char *path, const unsigned char *v, size_t n)
{
    FILE *f = fopen(path, "wb");
    if (!f) return -1;
    const int ok = fwrite(v, 1, n, f) == n;
    return (fclose(f) == 0 && ok) ? 0 : -1;
}

void bench_touch(const void *p, size_t bytes)
{
    if (p == NULL || bytes == 0) return;
    const volatile unsigned char *c = (const volatile unsigned char *)p;
    unsigned char sink = 0;
    for (size_t i = 0; i < bytes; i += 4096) sink ^= c[i];
    sink ^= c[bytes - 1];
    (void)sink;
}
