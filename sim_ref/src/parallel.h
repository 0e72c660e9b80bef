/* A parallel loop over independent items (frames, modes) on a fixed number of threads. Items are
 * handed out dynamically; results must be written by item index so they never depend on which
 * thread ran what. */
#ifndef PWFS_PARALLEL_H
#define PWFS_PARALLEL_H

typedef void (*pwfs_item_fn)(void *ctx, int thread, int item);

/* Runs fn(ctx, thread, item) for item in [0, n_items) on n_threads threads (thread in
 * [0, n_threads)); progress on stderr every ~2 s when label is not NULL. Returns 0, or -1 if the
 * threads could not be started. */
int pwfs_parallel_for(int n_items, int n_threads, pwfs_item_fn fn, void *ctx, const char *label);

#endif
