/* The platform layer of libpwfsrec_c99.a: none. The core alone, for an integrator who owns its
 * threads, their CPUs, priorities and memory locking, and runs both parts itself. */
#include "pwfsrec_platform.h"

pwfsrec_status pwfsrec_platform_start(pwfsrec_ctx *ctx, const pwfsrec_options *opt)
{
    (void)ctx;
    /* pinning and locking are the integrator's here; their PWFSREC_INFO_* bits say they were not done */
    return (opt->threads == 2 && opt->start_worker) ? PWFSREC_E_THREAD : PWFSREC_OK;
}

void pwfsrec_platform_stop(pwfsrec_ctx *ctx)
{
    (void)ctx;       /* never has a worker */
}
