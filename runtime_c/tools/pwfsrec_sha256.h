/* SHA-256 (FIPS 180-4) of a file, for pwfs-golden: `make install` records the digests of the
 * installed golden vectors and library with coreutils' sha256sum, and `pwfs-golden --installed`
 * recomputes them, so a corrupted vector file is reported as such instead of as a library that
 * computes wrong bits. Not part of the library (a tool's helper, like pwfsrec_npy). */
#ifndef PWFSREC_SHA256_H
#define PWFSREC_SHA256_H

#include <stddef.h>

/* 0 with the digest as 64 lowercase hex digits in hex; -1 when the file cannot be opened (errno
 * as fopen left it), -2 on a read error, each with one line in err. */
int pwfsrec_sha256_file(const char *path, char hex[65], char *err, size_t errlen);

#endif
