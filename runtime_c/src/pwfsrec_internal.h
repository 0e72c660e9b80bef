/* Internal to libpwfsrec: shared by pwfsrec_run.c and pwfsrec_init.c. */
#ifndef PWFSREC_INTERNAL_H
#define PWFSREC_INTERNAL_H

#include "pwfsrec.h"

#define PWFSREC_MAGIC 0x7077667372656331ull   /* "pwfsrec1" */

/* Runs `path` for one frame as part `part` of `n_parts` (the whole job when n_parts == 1). */
pwfsrec_status pwfsrec_run_program(pwfsrec_ctx *ctx, pwfsrec_path path, const void *frame, int is_f32,
                                   float *modes, int part, int n_parts, int n_ops_limit);
const pwfsrec_program *pwfsrec_program_of(const pwfsrec_model *m, pwfsrec_path path);
int pwfsrec_fpenv_ok(void);
void pwfsrec_cpu_relax(void);

#endif
