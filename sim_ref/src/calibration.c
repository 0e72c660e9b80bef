#include "calibration.h"

#include <stdlib.h>
#include <string.h>
#include "metadata.h"
#include "npy.h"
#include "outdir.h"

void pwfs_calibration_id(const pwfs_params *p, char out[17])
{
    char buf[8192];
    FILE *f = fmemopen(buf, sizeof buf - 1, "w");
    if (!f) {
        strcpy(out, "0000000000000000");
        return;
    }
    pwfs_params_write_json(p, f, "");
    fprintf(f, "physics %d", PWFS_PHYSICS_VERSION);
    long n = ftell(f);
    fclose(f);
    buf[n < (long)sizeof buf ? n : (long)sizeof buf - 1] = 0;
    pwfs_fingerprint(buf, out);
}

static int load_typed(const char *dir, const char *name, npy_dtype dtype, int ndim,
                      const size_t *shape, void **out, char *err, size_t errlen)
{
    char path[4400];
    if (pwfs_path(path, sizeof path, dir, name)) {
        snprintf(err, errlen, "path too long: %.300s", dir);
        return -1;
    }
    npy_array a;
    if (npy_read(path, &a, err, errlen)) return -1;
    int ok = a.dtype == dtype && a.ndim == ndim;
    for (int i = 0; ok && i < ndim; i++) ok = a.shape[i] == shape[i];
    if (!ok) {
        snprintf(err, errlen, "%s: unexpected dtype or shape for this calibration", path);
        npy_free(&a);
        return -1;
    }
    *out = a.data;
    return 0;
}

int pwfs_calibration_load(const char *dir, int what, pwfs_calibration *c, char *err, size_t errlen)
{
    memset(c, 0, sizeof *c);
    char path[4400];
    if (!pwfs_is_dir(dir)) {
        snprintf(err, errlen, "calibration directory %s does not exist (run pwfs-sim calibrate)", dir);
        return -1;
    }
    pwfs_path(path, sizeof path, dir, "metadata.json");
    char *json = pwfs_read_text(path, err, errlen);
    if (!json) return -1;
    pwfs_params_default(&c->p);
    int rc = pwfs_json_read_params(json, &c->p, err, errlen);
    if (rc == 0 && pwfs_json_string(json, "calibration_id", c->id, sizeof c->id) != 0) {
        snprintf(err, errlen, "%s has no calibration_id", path);
        rc = -1;
    }
    double nv = 0;
    if (rc == 0 && pwfs_json_number(json, "n_valid", &nv) != 0) {
        snprintf(err, errlen, "%s has no n_valid", path);
        rc = -1;
    }
    free(json);
    if (rc) return -1;
    if (pwfs_params_validate(&c->p, err, errlen)) return -1;
    c->n_valid = (int)nv;
    const size_t P = (size_t)c->p.pupil_px, H = (size_t)c->p.detector_px;
    const size_t nm = (size_t)c->p.n_modes, ns = 2 * (size_t)c->n_valid;
    const size_t s_pupil[2] = {P, P}, s_frame[2] = {H, H}, s_valid[2] = {4, (size_t)c->n_valid};
    const size_t s_ref[1] = {ns};
    if (load_typed(dir, "pupil.npy", NPY_U8, 2, s_pupil, (void **)&c->pupil, err, errlen) ||
        load_typed(dir, "reference_frame.npy", NPY_F32, 2, s_frame, (void **)&c->ref_frame, err,
                   errlen) ||
        load_typed(dir, "valid_pixels.npy", NPY_I32, 2, s_valid, (void **)&c->valid, err, errlen) ||
        load_typed(dir, "reference_slopes.npy", NPY_F32, 1, s_ref, (void **)&c->ref_slopes, err,
                   errlen) ||
        load_typed(dir, "pupil_footprint.npy", NPY_U8, 2, s_frame, (void **)&c->footprint, err,
                   errlen))
        goto fail;
    for (size_t i = 0; i < P * P; i++) c->n_pup += c->pupil[i];
    c->ref_norm = malloc(H * H * sizeof *c->ref_norm);
    if (!c->ref_norm) goto oom;
    double total = 0;
    for (size_t i = 0; i < H * H; i++) total += c->ref_frame[i];
    for (size_t i = 0; i < H * H; i++) c->ref_norm[i] = (float)(c->ref_frame[i] / total);
    if (what & PWFS_LOAD_RECONSTRUCTOR) {
        const size_t s_r[2] = {nm, ns};
        if (load_typed(dir, "reconstructor_slopes.npy", NPY_F32, 2, s_r, (void **)&c->R_slopes, err,
                       errlen))
            goto fail;
    }
    if (what & PWFS_LOAD_MODES) {
        const size_t s_m[3] = {nm, P, P};
        float *full = NULL;
        if (load_typed(dir, "kl_modes.npy", NPY_F32, 3, s_m, (void **)&full, err, errlen)) goto fail;
        c->modes = malloc(nm * (size_t)c->n_pup * sizeof *c->modes);
        if (!c->modes) {
            free(full);
            goto oom;
        }
        for (size_t m = 0; m < nm; m++)
            for (size_t i = 0, k = 0; i < P * P; i++)
                if (c->pupil[i]) c->modes[m * c->n_pup + k++] = full[m * P * P + i];
        free(full);
    }
    return 0;
oom:
    snprintf(err, errlen, "out of memory loading %s", dir);
fail:
    pwfs_calibration_free(c);
    return -1;
}

void pwfs_calibration_free(pwfs_calibration *c)
{
    free(c->pupil);
    free(c->modes);
    free(c->ref_frame);
    free(c->ref_norm);
    free(c->valid);
    free(c->ref_slopes);
    free(c->footprint);
    free(c->R_slopes);
    memset(c, 0, sizeof *c);
}
