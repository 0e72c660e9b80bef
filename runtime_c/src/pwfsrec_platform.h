/* Internal to libpwfsrec: what pwfsrec_init and pwfsrec_shutdown ask of an operating system.
 *
 * The core (every other file of src/ and kernels/) is plain C99 and calls only these two. Each
 * library links exactly one implementation: pwfsrec_posix.c (libpwfsrec.a, libpwfsrec_core.a:
 * worker thread, CPU pinning, mlockall, SCHED_FIFO) or pwfsrec_no_posix.c (libpwfsrec_c99.a: none
 * of them, for an integrator whose own threads call pwfsrec_run_part). */
#ifndef PWFSREC_PLATFORM_H
#define PWFSREC_PLATFORM_H

#include "pwfsrec.h"

/* After the core set-up of init (ctx valid but not yet published): lock memory, pin the caller,
 * start the worker as the options ask, setting ctx->info bits and ctx->have_worker. A status
 * other than OK leaves no thread running; init then clears the context. */
pwfsrec_status pwfsrec_platform_start(pwfsrec_ctx *ctx, const pwfsrec_options *opt);
/* Stops and joins the worker of a context with have_worker set. */
void pwfsrec_platform_stop(pwfsrec_ctx *ctx);

#endif
