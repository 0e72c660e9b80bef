#include "reconstructor.h"

#include <cblas.h>
#include <lapacke.h>
#include <stdio.h>
#include <stdlib.h>

int pwfs_pinv_svd(const float *D, int m, int n, double rcond, float *R, double *svals, int *kept,
                  char *err, size_t errlen)
{
    const int k = m < n ? m : n;
    double *A = malloc((size_t)m * n * sizeof *A);
    double *U = malloc((size_t)m * k * sizeof *U);
    double *VT = malloc((size_t)k * n * sizeof *VT);
    double *Rd = malloc((size_t)n * m * sizeof *Rd);
    if (!A || !U || !VT || !Rd) {
        snprintf(err, errlen, "out of memory (SVD of a %d x %d matrix)", m, n);
        free(A), free(U), free(VT), free(Rd);
        return -1;
    }
    for (size_t i = 0; i < (size_t)m * n; i++) A[i] = D[i];
    lapack_int info = LAPACKE_dgesdd(LAPACK_ROW_MAJOR, 'S', m, n, A, n, svals, U, k, VT, n);
    free(A);
    if (info != 0) {
        snprintf(err, errlen, "SVD failed (LAPACK dgesdd info %d)", (int)info);
        free(U), free(VT), free(Rd);
        return -1;
    }
    int keep = 0;
    while (keep < k && svals[keep] > 0 && svals[keep] >= rcond * svals[0]) keep++;
    /* R = V diag(1/s) U^T over the kept singular values: scale U's columns, then one GEMM. */
    for (int i = 0; i < m; i++)
        for (int j = 0; j < k; j++) U[(size_t)i * k + j] = j < keep ? U[(size_t)i * k + j] / svals[j] : 0.0;
    cblas_dgemm(CblasRowMajor, CblasTrans, CblasTrans, n, m, k, 1.0, VT, n, U, k, 0.0, Rd, m);
    for (size_t i = 0; i < (size_t)n * m; i++) R[i] = (float)Rd[i];
    free(U), free(VT), free(Rd);
    *kept = keep;
    return 0;
}
