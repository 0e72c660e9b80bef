/* metadata.json: the record of every parameter, seed and code version beside the arrays.
 * Written atomically (temporary file, then rename); read back by a small lookup that understands
 * the flat objects this project writes, not general JSON. */
#ifndef PWFS_METADATA_H
#define PWFS_METADATA_H

#include <stdint.h>
#include <stdio.h>
#include "params.h"

typedef struct {
    FILE *f;
    char path[4096];
    char tmp[4200];
} pwfs_textfile;

int pwfs_textfile_open(pwfs_textfile *t, const char *path, char *err, size_t errlen);
int pwfs_textfile_commit(pwfs_textfile *t, char *err, size_t errlen);
void pwfs_textfile_abort(pwfs_textfile *t);

/* Whole file as a NUL-terminated malloc'd string, or NULL with err. */
char *pwfs_read_text(const char *path, char *err, size_t errlen);

/* First occurrence of "key": <number> / "key": "<string>" anywhere in json. 0 when found. */
int pwfs_json_number(const char *json, const char *key, double *out);
int pwfs_json_string(const char *json, const char *key, char *out, size_t outlen);

/* Applies every "name": value of the object "params": {...} to p. */
int pwfs_json_read_params(const char *json, pwfs_params *p, char *err, size_t errlen);

/* 64-bit FNV-1a of a string, as 16 hex digits: identifies a calibration by its parameters. */
void pwfs_fingerprint(const char *text, char out[17]);

const char *pwfs_code_version(void);

#endif
