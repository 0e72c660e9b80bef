/* NumPy .npy files (format 1.0/2.0, little-endian, C order). Writes are atomic: the data goes to a
 * temporary file in the same directory, renamed over the target only once complete. */
#ifndef PWFS_NPY_H
#define PWFS_NPY_H

#include <stddef.h>
#include <stdint.h>

typedef enum { NPY_U8, NPY_U16, NPY_I32, NPY_F32, NPY_F64 } npy_dtype;

#define NPY_MAX_DIMS 4

typedef struct {
    npy_dtype dtype;
    int ndim;
    size_t shape[NPY_MAX_DIMS];
    void *data; /* malloc'd; free with npy_free */
} npy_array;

size_t npy_dtype_size(npy_dtype t);
size_t npy_count(const npy_array *a);

/* Returns 0, or -1 with one line in err. */
int npy_write(const char *path, npy_dtype dtype, int ndim, const size_t *shape, const void *data,
              char *err, size_t errlen);
/* npy_write to dir/name. */
int npy_write_in(const char *dir, const char *name, npy_dtype dtype, int ndim, const size_t *shape,
                 const void *data, char *err, size_t errlen);
int npy_read(const char *path, npy_array *out, char *err, size_t errlen);
void npy_free(npy_array *a);

/* Reads a file and converts float32/float64 contents to a new double array of the expected shape
 * (ndim, shape); -1 with a message naming the file on any mismatch. */
int npy_read_as_f64(const char *path, int ndim, const size_t *shape, double **out, char *err,
                    size_t errlen);

#endif
