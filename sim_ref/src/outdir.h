/* Output directories appear whole or not at all: files are written into DIR.tmp.<pid>, which
 * replaces DIR only once everything in it is complete. */
#ifndef PWFS_OUTDIR_H
#define PWFS_OUTDIR_H

#include <stddef.h>

typedef struct {
    char final[4096];
    char tmp[4200];
} pwfs_outdir;

int pwfs_outdir_begin(pwfs_outdir *o, const char *final, char *err, size_t errlen);
int pwfs_outdir_commit(pwfs_outdir *o, char *err, size_t errlen);
void pwfs_outdir_abort(pwfs_outdir *o);

/* out = dir + "/" + name; -1 if it does not fit. */
int pwfs_path(char *out, size_t outlen, const char *dir, const char *name);

int pwfs_is_dir(const char *path);
int pwfs_is_file(const char *path);

#endif
