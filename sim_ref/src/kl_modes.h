/* Karhunen-Loeve modes of von Karman turbulence over the pupil, by double diagonalisation in the
 * space of a DM's influence functions (docs/optics.md, "Modes and reconstructors"). */
#ifndef PWFS_KL_MODES_H
#define PWFS_KL_MODES_H

#include <stddef.h>
#include <stdint.h>
#include "params.h"

/* Computes the first p->n_modes KL modes.
 *   mask       pupil_px^2 pupil mask (pwfs_pupil_mask); n_pup = its number of ones
 *   modes      out, [n_modes][n_pup]: mode values on the pupil samples in row-major order,
 *              orthonormal: (1/n_pup) sum_k modes[i][k] modes[j][k] = delta_ij; piston-free
 *   variances  out, [n_modes]: turbulence variance of each mode (rad^2 at 500 nm for r0 = 1 m),
 *              non-increasing
 * Modes 0 and 1 are tip and tilt. Inside each degenerate eigenspace (the pairs of odd azimuthal
 * order) the modes are the x/y-mirror eigenvectors, the x-odd one first, and each mode's sign is
 * fixed (its first largest-|value| sample positive), so the basis is the same whatever LAPACK
 * kernels compute it. Returns 0, or -1 with one line in err. */
int pwfs_kl_modes(const pwfs_params *p, const uint8_t *mask, double *modes, double *variances,
                  char *err, size_t errlen);

#endif
