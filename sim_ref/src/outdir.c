#include "outdir.h"

#include <dirent.h>
#include <errno.h>
#include <signal.h>
#include <stdlib.h>
#include <stdio.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

int pwfs_path(char *out, size_t outlen, const char *dir, const char *name)
{
    return snprintf(out, outlen, "%s/%s", dir, name) < (int)outlen ? 0 : -1;
}

int pwfs_is_dir(const char *path)
{
    struct stat st;
    return stat(path, &st) == 0 && S_ISDIR(st.st_mode);
}

int pwfs_is_file(const char *path)
{
    struct stat st;
    return stat(path, &st) == 0 && S_ISREG(st.st_mode);
}

/* Our output directories are flat: remove the files, then the directory. */
static int remove_flat_dir(const char *path)
{
    DIR *d = opendir(path);
    if (!d) return -1;
    struct dirent *e;
    char file[4400];
    while ((e = readdir(d)) != NULL) {
        if (strcmp(e->d_name, ".") == 0 || strcmp(e->d_name, "..") == 0) continue;
        if (pwfs_path(file, sizeof file, path, e->d_name) == 0) unlink(file);
    }
    closedir(d);
    return rmdir(path);
}

/* mkdir -p of the directories above path. */
static int make_parents(const char *path)
{
    char buf[4096];
    size_t n = strlen(path);
    if (n >= sizeof buf) return -1;
    memcpy(buf, path, n + 1);
    for (size_t i = 1; i < n; i++) {
        if (buf[i] != '/') continue;
        buf[i] = 0;
        if (mkdir(buf, 0777) != 0 && errno != EEXIST) return -1;
        buf[i] = '/';
    }
    return 0;
}

/* Removes DIR.tmp.<pid> left by runs that were killed (their process is gone), so an interrupted
 * long run does not leave gigabytes behind when it is started again. */
static void remove_stale_tmp(const char *final)
{
    char parent[4096];
    const char *slash = strrchr(final, '/');
    const char *base = slash ? slash + 1 : final;
    if (slash) {
        size_t n = (size_t)(slash - final);
        if (n == 0) n = 1; /* "/x" */
        if (n >= sizeof parent) return;
        memcpy(parent, final, n);
        parent[n] = 0;
    } else {
        strcpy(parent, ".");
    }
    const size_t bl = strlen(base);
    DIR *d = opendir(parent);
    if (!d) return;
    struct dirent *e;
    char path[8400];
    while ((e = readdir(d)) != NULL) {
        if (strncmp(e->d_name, base, bl) != 0 || strncmp(e->d_name + bl, ".tmp.", 5) != 0) continue;
        char *end;
        long pid = strtol(e->d_name + bl + 5, &end, 10);
        if (*end || pid <= 0 || (kill((pid_t)pid, 0) != 0 && errno == ESRCH)) {
            snprintf(path, sizeof path, "%s/%s", parent, e->d_name);
            if (pid > 0 && *end == 0) remove_flat_dir(path);
        }
    }
    closedir(d);
}

int pwfs_outdir_begin(pwfs_outdir *o, const char *final, char *err, size_t errlen)
{
    size_t len = strlen(final);
    while (len > 1 && final[len - 1] == '/') len--;
    if (len >= sizeof o->final) {
        snprintf(err, errlen, "path too long: %s", final);
        return -1;
    }
    memcpy(o->final, final, len);
    o->final[len] = 0;
    snprintf(o->tmp, sizeof o->tmp, "%s.tmp.%ld", o->final, (long)getpid());
    remove_stale_tmp(o->final);
    if (pwfs_is_dir(o->tmp)) remove_flat_dir(o->tmp);
    if (make_parents(o->tmp) != 0 || mkdir(o->tmp, 0777) != 0) {
        snprintf(err, errlen, "cannot create %s: %s", o->tmp, strerror(errno));
        return -1;
    }
    return 0;
}

int pwfs_outdir_commit(pwfs_outdir *o, char *err, size_t errlen)
{
    char old[4300];
    snprintf(old, sizeof old, "%s.old.%ld", o->final, (long)getpid());
    int had_old = 0;
    if (pwfs_is_dir(o->final)) {
        if (rename(o->final, old) != 0) {
            snprintf(err, errlen, "cannot replace %s: %s", o->final, strerror(errno));
            return -1;
        }
        had_old = 1;
    } else if (access(o->final, F_OK) == 0) {
        snprintf(err, errlen, "%s exists and is not a directory", o->final);
        return -1;
    }
    if (rename(o->tmp, o->final) != 0) {
        snprintf(err, errlen, "cannot create %s: %s", o->final, strerror(errno));
        if (had_old) rename(old, o->final);
        return -1;
    }
    if (had_old) remove_flat_dir(old);
    return 0;
}

void pwfs_outdir_abort(pwfs_outdir *o)
{
    if (pwfs_is_dir(o->tmp)) remove_flat_dir(o->tmp);
}
