#include "parallel.h"

#include <pthread.h>
#include <stdio.h>
#include <time.h>

typedef struct {
    pthread_mutex_t lock;
    int next, done, n_items;
    pwfs_item_fn fn;
    void *ctx;
    const char *label;
    double t_start, t_last;
} pool;

typedef struct {
    pool *pl;
    int thread;
} worker_arg;

static double now_s(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + 1e-9 * t.tv_nsec;
}

static void *worker(void *arg)
{
    worker_arg *wa = arg;
    pool *pl = wa->pl;
    for (;;) {
        pthread_mutex_lock(&pl->lock);
        const int item = pl->next < pl->n_items ? pl->next++ : -1;
        pthread_mutex_unlock(&pl->lock);
        if (item < 0) break;
        pl->fn(pl->ctx, wa->thread, item);
        pthread_mutex_lock(&pl->lock);
        pl->done++;
        if (pl->label) {
            const double t = now_s();
            if (t - pl->t_last > 2.0 || pl->done == pl->n_items) {
                const double rate = pl->done / (t - pl->t_start);
                fprintf(stderr, "%s: %d/%d (%.1f/s, %.0f s left)\n", pl->label, pl->done,
                        pl->n_items, rate, (pl->n_items - pl->done) / rate);
                pl->t_last = t;
            }
        }
        pthread_mutex_unlock(&pl->lock);
    }
    return NULL;
}

int pwfs_parallel_for(int n_items, int n_threads, pwfs_item_fn fn, void *ctx, const char *label)
{
    enum { MAX_THREADS = 64 };
    if (n_threads < 1) n_threads = 1;
    if (n_threads > MAX_THREADS) n_threads = MAX_THREADS;
    pool pl = {PTHREAD_MUTEX_INITIALIZER, 0, 0, n_items, fn, ctx, label, now_s(), now_s()};
    pthread_t tid[MAX_THREADS];
    worker_arg args[MAX_THREADS];
    int started = 0;
    for (int t = 1; t < n_threads; t++) {
        args[t].pl = &pl;
        args[t].thread = t;
        if (pthread_create(&tid[t], NULL, worker, &args[t]) != 0) break;
        started = t;
    }
    args[0].pl = &pl;
    args[0].thread = 0;
    worker(&args[0]);
    for (int t = 1; t <= started; t++) pthread_join(tid[t], NULL);
    pthread_mutex_destroy(&pl.lock);
    return pl.done == n_items ? 0 : -1;
}
