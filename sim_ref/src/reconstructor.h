/* Linear reconstructors: truncated-SVD pseudo-inverse of an interaction matrix
 * (docs/optics.md, "Modes and reconstructors"). */
#ifndef PWFS_RECONSTRUCTOR_H
#define PWFS_RECONSTRUCTOR_H

#include <stddef.h>

/* D: row-major m x n (measurements x modes). Writes R: row-major n x m with modes = R y, the
 * singular values (min(m, n), descending) and the number kept (s >= rcond * s_max).
 * Returns 0, or -1 with one line in err. */
int pwfs_pinv_svd(const float *D, int m, int n, double rcond, float *R, double *svals, int *kept,
                  char *err, size_t errlen);

#endif
