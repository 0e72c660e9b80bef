#include "opd_maps.h"

#include <stdio.h>
#include <string.h>
#include "sha256.h"

static double value(const pwfs_opd_maps *m, size_t k)
{
    return m->arr.dtype == NPY_F64 ? ((const double *)m->arr.data)[k]
                                   : (double)((const float *)m->arr.data)[k];
}

int pwfs_opd_maps_load(const char *path, int pupil_px, const uint8_t *pupil, pwfs_opd_maps *m,
                       char *err, size_t errlen)
{
    memset(m, 0, sizeof *m);
    m->path = path;
    if (npy_read(path, &m->arr, err, errlen)) return -1;
    const npy_array *a = &m->arr;
    if (a->dtype != NPY_F32 && a->dtype != NPY_F64) {
        snprintf(err, errlen, "--maps %s: expected float32 or float64 OPD maps", path);
        goto bad;
    }
    if (a->ndim != 3 || a->shape[0] < 1 || a->shape[1] != (size_t)pupil_px ||
        a->shape[2] != (size_t)pupil_px) {
        char have[96] = "";
        int len = 0;
        for (int d = 0; d < a->ndim; d++)
            len += snprintf(have + len, sizeof have - (size_t)len, d ? "x%zu" : "%zu", a->shape[d]);
        snprintf(err, errlen, "--maps %s: shape %s, expected N x %d x %d (N >= 1, the pupil grid)",
                 path, a->ndim ? have : "()", pupil_px, pupil_px);
        goto bad;
    }
    m->n = a->shape[0];
    m->P = (size_t)pupil_px;
    const size_t P2 = m->P * m->P;
    for (size_t i = 0; i < m->n; i++)
        for (size_t k = 0; k < P2; k++) {
            if (!pupil[k]) continue;
            const double v = value(m, i * P2 + k);
            if (!(v >= -1e9 && v <= 1e9)) {
                snprintf(err, errlen, "--maps %s: map %zu holds a non-finite or absurd OPD (|opd| > 1e9 nm) "
                         "inside the pupil", path, i);
                goto bad;
            }
        }
    if (pwfs_sha256_file(path, m->sha256, err, errlen)) goto bad;
    return 0;
bad:
    npy_free(&m->arr);
    return -1;
}

void pwfs_opd_maps_get(const pwfs_opd_maps *m, size_t i, const uint8_t *pupil, double *opd_nm)
{
    const size_t P2 = m->P * m->P;
    for (size_t k = 0; k < P2; k++) opd_nm[k] = pupil[k] ? value(m, i * P2 + k) : 0.0;
}

const char *pwfs_opd_maps_dtype(const pwfs_opd_maps *m)
{
    return m->arr.dtype == NPY_F64 ? "float64" : "float32";
}

void pwfs_opd_maps_free(pwfs_opd_maps *m) { npy_free(&m->arr); }
