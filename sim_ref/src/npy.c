#include "npy.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

static const char *DESCR[] = {"|u1", "<u2", "<i4", "<f4", "<f8"};
static const size_t SIZE[] = {1, 2, 4, 4, 8};

size_t npy_dtype_size(npy_dtype t) { return SIZE[t]; }

size_t npy_count(const npy_array *a)
{
    size_t n = 1;
    for (int i = 0; i < a->ndim; i++) n *= a->shape[i];
    return n;
}

int npy_write(const char *path, npy_dtype dtype, int ndim, const size_t *shape, const void *data,
              char *err, size_t errlen)
{
    char header[512];
    int len = snprintf(header, sizeof header, "{'descr': '%s', 'fortran_order': False, 'shape': (",
                       DESCR[dtype]);
    size_t count = 1;
    for (int i = 0; i < ndim; i++) {
        len += snprintf(header + len, sizeof header - (size_t)len, "%zu%s", shape[i],
                        ndim == 1 ? "," : (i + 1 < ndim ? ", " : ""));
        count *= shape[i];
    }
    len += snprintf(header + len, sizeof header - (size_t)len, "), }");
    /* Pad so the data starts 64-byte aligned (what NumPy itself does), ending in '\n'. */
    int version = 1, prefix = 10;
    int total = ((prefix + len + 1 + 63) / 64) * 64;
    if (total - prefix > 65535) {
        version = 2;
        prefix = 12;
        total = ((prefix + len + 1 + 63) / 64) * 64;
    }
    while (prefix + len + 1 < total) header[len++] = ' ';
    header[len++] = '\n';

    char tmp[4200];
    if (snprintf(tmp, sizeof tmp, "%s.tmp.%ld", path, (long)getpid()) >= (int)sizeof tmp) {
        snprintf(err, errlen, "path too long: %s", path);
        return -1;
    }
    FILE *f = fopen(tmp, "wb");
    if (!f) {
        snprintf(err, errlen, "cannot write %s: %s", path, strerror(errno));
        return -1;
    }
    unsigned char magic[12] = {0x93, 'N', 'U', 'M', 'P', 'Y', (unsigned char)version, 0};
    size_t hl = (size_t)len;
    if (version == 1) {
        magic[8] = (unsigned char)(hl & 0xff);
        magic[9] = (unsigned char)(hl >> 8);
    } else {
        for (int i = 0; i < 4; i++) magic[8 + i] = (unsigned char)((hl >> (8 * i)) & 0xff);
    }
    int ok = fwrite(magic, 1, (size_t)prefix, f) == (size_t)prefix &&
             fwrite(header, 1, hl, f) == hl &&
             (count == 0 || fwrite(data, SIZE[dtype], count, f) == count);
    ok = (fclose(f) == 0) && ok;
    if (!ok || rename(tmp, path) != 0) {
        snprintf(err, errlen, "cannot write %s: %s", path, strerror(errno));
        remove(tmp);
        return -1;
    }
    return 0;
}

int npy_write_in(const char *dir, const char *name, npy_dtype dtype, int ndim, const size_t *shape,
                 const void *data, char *err, size_t errlen)
{
    char path[4400];
    if (snprintf(path, sizeof path, "%s/%s", dir, name) >= (int)sizeof path) {
        snprintf(err, errlen, "path too long: %.300s", dir);
        return -1;
    }
    return npy_write(path, dtype, ndim, shape, data, err, errlen);
}

int npy_read(const char *path, npy_array *out, char *err, size_t errlen)
{
    memset(out, 0, sizeof *out);
    FILE *f = fopen(path, "rb");
    if (!f) {
        snprintf(err, errlen, "cannot read %s: %s", path, strerror(errno));
        return -1;
    }
    unsigned char magic[12];
    char header[4096];
    size_t hl = 0;
    if (fread(magic, 1, 10, f) != 10 || memcmp(magic, "\x93NUMPY", 6) != 0) goto bad;
    if (magic[6] == 1) {
        hl = (size_t)magic[8] | ((size_t)magic[9] << 8);
    } else if (magic[6] == 2 || magic[6] == 3) {
        if (fread(magic + 10, 1, 2, f) != 2) goto bad;
        hl = (size_t)magic[8] | ((size_t)magic[9] << 8) | ((size_t)magic[10] << 16) |
             ((size_t)magic[11] << 24);
    } else {
        goto bad;
    }
    if (hl >= sizeof header || fread(header, 1, hl, f) != hl) goto bad;
    header[hl] = 0;
    {
        const char *d = strstr(header, "'descr':");
        if (!d) goto bad;
        d = strchr(d + 8, '\'');
        if (!d) goto bad;
        int found = 0;
        for (int t = 0; t < 5; t++)
            if (strncmp(d + 1, DESCR[t], 3) == 0 && d[4] == '\'') {
                out->dtype = (npy_dtype)t;
                found = 1;
            }
        if (!found && strncmp(d + 1, "<u1'", 4) == 0) {
            out->dtype = NPY_U8;
            found = 1;
        }
        if (!found) {
            fclose(f);
            snprintf(err, errlen, "%s: unsupported dtype (need uint8, uint16, int32, float32, float64)",
                     path);
            return -1;
        }
        const char *fo = strstr(header, "'fortran_order':");
        if (!fo || strncmp(fo + 16, " False", 6) != 0) {
            fclose(f);
            snprintf(err, errlen, "%s: Fortran-ordered arrays are not supported", path);
            return -1;
        }
        const char *s = strstr(header, "'shape':");
        if (!s || !(s = strchr(s, '('))) goto bad;
        s++;
        out->ndim = 0;
        while (*s && *s != ')') {
            while (*s == ' ' || *s == ',') s++;
            if (*s == ')') break;
            char *end;
            unsigned long long v = strtoull(s, &end, 10);
            if (end == s || out->ndim >= NPY_MAX_DIMS) goto bad;
            out->shape[out->ndim++] = (size_t)v;
            s = end;
        }
    }
    {
        size_t n = npy_count(out);
        out->data = malloc(n ? n * SIZE[out->dtype] : 1);
        if (!out->data) {
            fclose(f);
            snprintf(err, errlen, "%s: out of memory", path);
            return -1;
        }
        if (fread(out->data, SIZE[out->dtype], n, f) != n) {
            npy_free(out);
            fclose(f);
            snprintf(err, errlen, "%s: file is truncated", path);
            return -1;
        }
    }
    fclose(f);
    return 0;
bad:
    fclose(f);
    snprintf(err, errlen, "%s: not a valid .npy file", path);
    return -1;
}

void npy_free(npy_array *a)
{
    free(a->data);
    a->data = NULL;
}

int npy_read_as_f64(const char *path, int ndim, const size_t *shape, double **out, char *err,
                    size_t errlen)
{
    npy_array a;
    if (npy_read(path, &a, err, errlen)) return -1;
    int ok = a.ndim == ndim && (a.dtype == NPY_F32 || a.dtype == NPY_F64);
    for (int i = 0; ok && i < ndim; i++) ok = a.shape[i] == shape[i];
    if (!ok) {
        char want[64] = "";
        int len = 0;
        for (int i = 0; i < ndim; i++)
            len += snprintf(want + len, sizeof want - (size_t)len, i ? "x%zu" : "%zu", shape[i]);
        snprintf(err, errlen, "%s: expected a float32 or float64 array of shape %s", path, want);
        npy_free(&a);
        return -1;
    }
    size_t n = npy_count(&a);
    double *d = malloc(n * sizeof *d);
    if (!d) {
        npy_free(&a);
        snprintf(err, errlen, "%s: out of memory", path);
        return -1;
    }
    for (size_t i = 0; i < n; i++)
        d[i] = a.dtype == NPY_F32 ? (double)((const float *)a.data)[i] : ((const double *)a.data)[i];
    npy_free(&a);
    *out = d;
    return 0;
}
