/* .npy reading/writing for the runtime's tools (see pwfsrec_npy.h). */
#include "pwfsrec_npy.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static size_t dtype_size(const char *d)
{
    if (!strcmp(d, "<u2")) return 2;
    if (!strcmp(d, "<f4") || !strcmp(d, "<i4")) return 4;
    return 0;
}

int pwfsrec_npy_read(const char *path, pwfsrec_npy_array *a, char *err, size_t errlen)
{
    memset(a, 0, sizeof *a);
    FILE *f = fopen(path, "rb");
    if (!f) { snprintf(err, errlen, "%s: cannot open", path); return -1; }
    unsigned char pre[12];
    if (fread(pre, 1, 10, f) != 10 || memcmp(pre, "\x93NUMPY", 6) != 0) {
        snprintf(err, errlen, "%s: not a .npy file", path); fclose(f); return -1;
    }
    size_t hlen = pre[8] | ((size_t)pre[9] << 8);
    if (pre[6] >= 2) {
        if (fread(pre + 10, 1, 2, f) != 2) { snprintf(err, errlen, "%s: truncated", path); fclose(f); return -1; }
        hlen |= ((size_t)pre[10] << 16) | ((size_t)pre[11] << 24);
    }
    char *hdr = calloc(1, hlen + 1);
    if (!hdr || fread(hdr, 1, hlen, f) != hlen) {
        snprintf(err, errlen, "%s: truncated header", path); free(hdr); fclose(f); return -1;
    }
    const char *d = strstr(hdr, "'descr':"), *fo = strstr(hdr, "'fortran_order':"), *sh = strstr(hdr, "'shape':");
    if (!d || !fo || !sh || sscanf(d, "'descr': '%7[^']'", a->dtype) != 1) {
        snprintf(err, errlen, "%s: unreadable header", path); free(hdr); fclose(f); return -1;
    }
    if (strstr(fo, "True") == fo + strlen("'fortran_order': ")) {
        snprintf(err, errlen, "%s: Fortran order is not supported", path); free(hdr); fclose(f); return -1;
    }
    const char *p = strchr(sh, '(');
    a->count = 1;
    for (p = p ? p + 1 : NULL; p != NULL;) {
        while (*p == ' ' || *p == ',') p++;
        if (*p == ')') break;
        char *end;
        const long long v = strtoll(p, &end, 10);
        if (end == p || v < 0 || a->ndim == 8) { p = NULL; break; }
        a->shape[a->ndim++] = v;
        a->count *= (size_t)v;
        p = end;
    }
    if (p == NULL) { snprintf(err, errlen, "%s: unreadable shape", path); free(hdr); fclose(f); return -1; }
    free(hdr);
    const size_t es = dtype_size(a->dtype);
    if (es == 0) { snprintf(err, errlen, "%s: dtype %s not supported (uint16, int32, float32)", path, a->dtype); fclose(f); return -1; }
    a->data = malloc(a->count * es + 1);
    if (!a->data || fread(a->data, es, a->count, f) != a->count) {
        snprintf(err, errlen, "%s: truncated data", path); free(a->data); a->data = NULL; fclose(f); return -1;
    }
    fclose(f);
    return 0;
}

int pwfsrec_npy_write(const char *path, const char *dtype, int ndim, const int64_t *shape, const void *data,
                      size_t elem_size, char *err, size_t errlen)
{
    char hdr[256], shp[128] = "";
    size_t count = 1;
    for (int i = 0; i < ndim; i++) {
        char t[32];
        snprintf(t, sizeof t, "%lld,%s", (long long)shape[i], (ndim > 1 && i < ndim - 1) ? " " : "");
        strncat(shp, t, sizeof shp - strlen(shp) - 1);
        count *= (size_t)shape[i];
    }
    if (ndim > 1) shp[strlen(shp) - 1] = '\0';        /* (a, b) not (a, b,) */
    int n = snprintf(hdr, sizeof hdr, "{'descr': '%s', 'fortran_order': False, 'shape': (%s), }", dtype, shp);
    int total = 10 + n + 1;
    int pad = (64 - total % 64) % 64;
    char tmp[4096];
    snprintf(tmp, sizeof tmp, "%s.tmp", path);
    FILE *f = fopen(tmp, "wb");
    if (!f) { snprintf(err, errlen, "%s: cannot write", tmp); return -1; }
    const unsigned hl = (unsigned)(n + pad + 1);
    unsigned char pre[10] = {0x93, 'N', 'U', 'M', 'P', 'Y', 1, 0, (unsigned char)(hl & 0xFF), (unsigned char)(hl >> 8)};
    fwrite(pre, 1, 10, f);
    fwrite(hdr, 1, (size_t)n, f);
    for (int i = 0; i < pad; i++) fputc(' ', f);
    fputc('\n', f);
    const int ok = fwrite(data, elem_size, count, f) == count;
    if (fclose(f) != 0 || !ok || rename(tmp, path) != 0) {
        snprintf(err, errlen, "%s: write failed", path); remove(tmp); return -1;
    }
    return 0;
}
