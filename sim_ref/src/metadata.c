#include "metadata.h"

#include <errno.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#ifndef PWFS_CODE_VERSION
#define PWFS_CODE_VERSION "unknown"
#endif

const char *pwfs_code_version(void) { return PWFS_CODE_VERSION; }

int pwfs_textfile_open(pwfs_textfile *t, const char *path, char *err, size_t errlen)
{
    if (strlen(path) >= sizeof t->path) {
        snprintf(err, errlen, "path too long: %s", path);
        return -1;
    }
    strcpy(t->path, path);
    snprintf(t->tmp, sizeof t->tmp, "%s.tmp.%ld", path, (long)getpid());
    t->f = fopen(t->tmp, "w");
    if (!t->f) {
        snprintf(err, errlen, "cannot write %s: %s", path, strerror(errno));
        return -1;
    }
    return 0;
}

int pwfs_textfile_commit(pwfs_textfile *t, char *err, size_t errlen)
{
    int bad = ferror(t->f);
    bad |= fclose(t->f) != 0;
    t->f = NULL;
    if (bad || rename(t->tmp, t->path) != 0) {
        snprintf(err, errlen, "cannot write %s: %s", t->path, strerror(errno));
        remove(t->tmp);
        return -1;
    }
    return 0;
}

void pwfs_textfile_abort(pwfs_textfile *t)
{
    if (t->f) fclose(t->f);
    t->f = NULL;
    remove(t->tmp);
}

char *pwfs_read_text(const char *path, char *err, size_t errlen)
{
    FILE *f = fopen(path, "rb");
    if (!f) {
        snprintf(err, errlen, "cannot read %s: %s", path, strerror(errno));
        return NULL;
    }
    size_t cap = 4096, len = 0;
    char *buf = malloc(cap);
    size_t got;
    while (buf && (got = fread(buf + len, 1, cap - len - 1, f)) > 0) {
        len += got;
        if (len + 1 == cap) {
            char *nb = realloc(buf, cap * 2);
            if (!nb) {
                free(buf);
                buf = NULL;
                break;
            }
            buf = nb;
            cap *= 2;
        }
    }
    fclose(f);
    if (!buf) {
        snprintf(err, errlen, "%s: out of memory", path);
        return NULL;
    }
    buf[len] = 0;
    return buf;
}

static const char *find_value(const char *json, const char *key)
{
    size_t kl = strlen(key);
    for (const char *s = strchr(json, '"'); s; s = strchr(s + 1, '"')) {
        if (strncmp(s + 1, key, kl) == 0 && s[kl + 1] == '"') {
            const char *v = s + kl + 2;
            while (*v == ' ' || *v == '\t' || *v == '\n' || *v == '\r') v++;
            if (*v != ':') continue;
            v++;
            while (*v == ' ' || *v == '\t' || *v == '\n' || *v == '\r') v++;
            return v;
        }
    }
    return NULL;
}

int pwfs_json_number(const char *json, const char *key, double *out)
{
    const char *v = find_value(json, key);
    if (!v) return -1;
    char *end;
    double d = strtod(v, &end);
    if (end == v) return -1;
    *out = d;
    return 0;
}

int pwfs_json_string(const char *json, const char *key, char *out, size_t outlen)
{
    const char *v = find_value(json, key);
    if (!v || *v != '"') return -1;
    const char *e = strchr(v + 1, '"');
    if (!e || (size_t)(e - v - 1) >= outlen) return -1;
    memcpy(out, v + 1, (size_t)(e - v - 1));
    out[e - v - 1] = 0;
    return 0;
}

int pwfs_json_read_params(const char *json, pwfs_params *p, char *err, size_t errlen)
{
    const char *v = find_value(json, "params");
    if (!v || *v != '{') {
        snprintf(err, errlen, "metadata has no \"params\" object");
        return -1;
    }
    const char *end = strchr(v, '}');
    if (!end) {
        snprintf(err, errlen, "metadata \"params\" object is not closed");
        return -1;
    }
    for (int i = 0; i < pwfs_params_count(); i++) {
        const char *name = pwfs_params_name(i);
        const char *val = find_value(v, name);
        if (!val || val > end) {
            snprintf(err, errlen, "metadata params lack \"%s\"", name);
            return -1;
        }
        char num[64];
        size_t n = strcspn(val, ",}\n ");
        if (n == 0 || n >= sizeof num) {
            snprintf(err, errlen, "metadata param \"%s\" is not a number", name);
            return -1;
        }
        memcpy(num, val, n);
        num[n] = 0;
        if (pwfs_params_set(p, name, num, err, errlen) != 1) return -1;
    }
    return 0;
}

void pwfs_fingerprint(const char *text, char out[17])
{
    uint64_t h = 0xCBF29CE484222325ULL;
    for (const unsigned char *s = (const unsigned char *)text; *s; s++) {
        h ^= *s;
        h *= 0x100000001B3ULL;
    }
    snprintf(out, 17, "%016llx", (unsigned long long)h);
}
