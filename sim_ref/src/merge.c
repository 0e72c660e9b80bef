/* `pwfs-sim merge`: concatenates the shards of one dataset (same dataset_group) back into one
 * directory, byte-identical to an unsharded run's arrays. */
#include <stdlib.h>
#include <string.h>
#include "commands.h"
#include "metadata.h"
#include "npy.h"
#include "outdir.h"

static const char *ARRAYS[] = {"frames.npy", "frames_noiseless.npy", "maps_nm.npy", "coeffs.npy",
                               "rms_nm.npy", "rss_nm.npy", "pupil_flux_fraction.npy",
                               "linear_slopes.npy"};
#define N_ARRAYS (sizeof ARRAYS / sizeof ARRAYS[0])

typedef struct {
    const char *dir;
    char *json;
    long first, n;
} shard;

static int by_first(const void *a, const void *b)
{
    const shard *x = a, *y = b;
    return (x->first > y->first) - (x->first < y->first);
}

int pwfs_cmd_merge(int argc, char **argv)
{
    char err[512];
    const char *out = NULL;
    shard *sh = calloc((size_t)(argc > 0 ? argc : 1), sizeof *sh);
    int ns = 0, rc = 2;
    pwfs_outdir od;
    memset(&od, 0, sizeof od);
    if (!sh) return 1;
    for (int i = 0; i < argc; i++) {
        if (!strcmp(argv[i], "--out") && i + 1 < argc) {
            out = argv[++i];
        } else if (strncmp(argv[i], "--", 2) == 0) {
            snprintf(err, sizeof err, "unknown option '%s'", argv[i]);
            goto bad;
        } else {
            sh[ns++].dir = argv[i];
        }
    }
    if (!out || ns == 0) {
        snprintf(err, sizeof err, "usage: pwfs-sim merge --out DIR SHARD_DIR...");
        goto bad;
    }
    char group0[17] = "";
    long total = -1;
    for (int k = 0; k < ns; k++) {
        char path[4400], group[17];
        double first, n, t;
        pwfs_path(path, sizeof path, sh[k].dir, "metadata.json");
        sh[k].json = pwfs_read_text(path, err, sizeof err);
        if (!sh[k].json) goto bad;
        if (pwfs_json_string(sh[k].json, "dataset_group", group, sizeof group) ||
            pwfs_json_number(sh[k].json, "first_frame", &first) ||
            pwfs_json_number(sh[k].json, "n_frames", &n) ||
            pwfs_json_number(sh[k].json, "n_frames_total", &t)) {
            snprintf(err, sizeof err, "%s is not a pwfs-sim dataset", sh[k].dir);
            goto bad;
        }
        if (k == 0) {
            strcpy(group0, group);
            total = (long)t;
        } else if (strcmp(group, group0) != 0) {
            snprintf(err, sizeof err, "%s belongs to another dataset than %s", sh[k].dir, sh[0].dir);
            goto bad;
        }
        sh[k].first = (long)first;
        sh[k].n = (long)n;
    }
    qsort(sh, (size_t)ns, sizeof *sh, by_first);
    for (int k = 0, next = 0; k < ns; k++) {
        if (sh[k].first != next) {
            snprintf(err, sizeof err, "shards do not cover frames %d.. contiguously (at %s)", next,
                     sh[k].dir);
            goto bad;
        }
        next += (int)sh[k].n;
        if (k == ns - 1 && next != total) {
            snprintf(err, sizeof err, "shards hold %d of the %ld frames", next, total);
            goto bad;
        }
    }
    rc = 1;
    if (pwfs_outdir_begin(&od, out, err, sizeof err)) goto fail;
    for (size_t a = 0; a < N_ARRAYS; a++) {
        char path[4400];
        pwfs_path(path, sizeof path, sh[0].dir, ARRAYS[a]);
        if (!pwfs_is_file(path)) continue;
        npy_array first;
        if (npy_read(path, &first, err, sizeof err)) goto fail;
        const size_t item = npy_count(&first) / (first.shape[0] ? first.shape[0] : 1) *
                            npy_dtype_size(first.dtype);
        size_t shape[NPY_MAX_DIMS];
        memcpy(shape, first.shape, sizeof shape);
        shape[0] = (size_t)total;
        char *all = malloc(item * (size_t)total + 1);
        if (!all) {
            npy_free(&first);
            snprintf(err, sizeof err, "out of memory merging %s", ARRAYS[a]);
            goto fail;
        }
        memcpy(all, first.data, item * first.shape[0]);
        size_t at = first.shape[0];
        const npy_dtype t = first.dtype;
        const int ndim = first.ndim;
        npy_free(&first);
        for (int k = 1; k < ns; k++) {
            npy_array arr;
            pwfs_path(path, sizeof path, sh[k].dir, ARRAYS[a]);
            if (npy_read(path, &arr, err, sizeof err)) {
                free(all);
                goto fail;
            }
            int ok = arr.dtype == t && arr.ndim == ndim && arr.shape[0] == (size_t)sh[k].n;
            for (int d = 1; ok && d < ndim; d++) ok = arr.shape[d] == shape[d];
            if (ok) memcpy(all + at * item, arr.data, item * arr.shape[0]);
            at += arr.shape[0];
            npy_free(&arr);
            if (!ok) {
                free(all);
                snprintf(err, sizeof err, "%.300s: shape differs from the first shard", path);
                goto fail;
            }
        }
        pwfs_path(path, sizeof path, od.tmp, ARRAYS[a]);
        int w = npy_write(path, t, ndim, shape, all, err, sizeof err);
        free(all);
        if (w) goto fail;
    }
    {
        /* The first shard's metadata, re-stated for the whole dataset. */
        char path[4400];
        pwfs_path(path, sizeof path, od.tmp, "metadata.json");
        pwfs_textfile tf;
        if (pwfs_textfile_open(&tf, path, err, sizeof err)) goto fail;
        const char *j = sh[0].json;
        const char *cut = strstr(j, "\"first_frame\"");
        const char *rest = cut ? strstr(cut, "\"n_modes\"") : NULL;
        if (!cut || !rest) {
            pwfs_textfile_abort(&tf);
            snprintf(err, sizeof err, "%s/metadata.json has an unexpected layout", sh[0].dir);
            goto fail;
        }
        fwrite(j, 1, (size_t)(cut - j), tf.f);
        fprintf(tf.f, "\"first_frame\": 0,\n  \"n_frames\": %ld,\n  \"shard\": {\"index\": 0, \"count\": 1},\n"
                      "  \"merged_from_shards\": %d,\n  ", total, ns);
        fputs(rest, tf.f);
        if (pwfs_textfile_commit(&tf, err, sizeof err)) goto fail;
    }
    if (pwfs_outdir_commit(&od, err, sizeof err)) goto fail;
    fprintf(stderr, "merge: wrote %ld frames from %d shards to %s\n", total, ns, out);
    rc = 0;
    goto done;
bad:
fail:
    fprintf(stderr, "pwfs-sim merge: %s\n", err);
    if (od.tmp[0]) pwfs_outdir_abort(&od);
done:
    for (int k = 0; k < ns; k++) free(sh[k].json);
    free(sh);
    return rc;
}
