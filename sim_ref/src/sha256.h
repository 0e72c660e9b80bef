/* SHA-256 (FIPS 180-4) of a file: names the input a dataset was made from, so the record outlives
 * the file's path. */
#ifndef PWFS_SHA256_H
#define PWFS_SHA256_H

#include <stddef.h>

/* hex: 64 lowercase hex digits + NUL. Returns 0, or -1 with one line in err. */
int pwfs_sha256_file(const char *path, char hex[65], char *err, size_t errlen);

#endif
