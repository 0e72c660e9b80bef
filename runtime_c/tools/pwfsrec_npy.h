/* Minimal .npy (format 1.0/2.0) reading and writing for the runtime's tools (pwfs-reconstruct,
 * pwfs-golden, the benchmarks): little-endian uint16, int32, float32, C order. Not part of the
 * library (it allocates). Prefixed pwfsrec_npy_ because the simulator's sim_ref/src/npy.h exports
 * npy_read / npy_write with other signatures: unprefixed, a program linking both would get
 * whichever definition the linker saw first. */
#ifndef PWFSREC_NPY_H
#define PWFSREC_NPY_H

#include <stddef.h>
#include <stdint.h>

typedef struct {
    char dtype[8];        /* "<u2", "<f4", "<i4" */
    int ndim;
    int64_t shape[8];
    size_t count;         /* product of shape */
    void *data;           /* malloc'ed, caller frees */
} pwfsrec_npy_array;

/* 0 on success; otherwise -1 with one line in err. */
int pwfsrec_npy_read(const char *path, pwfsrec_npy_array *a, char *err, size_t errlen);
/* Writes to path.tmp then renames, so a failed run leaves no half file. */
int pwfsrec_npy_write(const char *path, const char *dtype, int ndim, const int64_t *shape, const void *data,
                      size_t elem_size, char *err, size_t errlen);

#endif
