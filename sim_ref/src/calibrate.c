/* `pwfs-sim calibrate`: KL modes, reference frame, valid pixels, push-pull interaction matrices
 * and their SVD reconstructors, for one set of parameters. */
#include <cblas.h>
#include <stdlib.h>
#include <string.h>
#include "calibration.h"
#include "commands.h"
#include "kl_modes.h"
#include "metadata.h"
#include "npy.h"
#include "outdir.h"
#include "parallel.h"
#include "pupil.h"
#include "pyramid.h"
#include "reconstructor.h"
#include "slopes.h"

typedef struct {
    const pwfs_params *p;
    const pwfs_pyramid *py;
    pwfs_pyramid_work **work;
    double **opd;
    float **frame_plus, **frame_minus, **tmp_a, **tmp_b;
    const float *modes; /* [n_modes][n_pup] */
    const int32_t *pupil_idx;
    int n_pup, n_valid, n_modes, n_pix;
    const int32_t *valid;
    const float *ref_slopes, *ref_norm;
    float *D_slopes; /* [n_slopes][n_modes] */
    float *D_frame;  /* [n_pix][n_modes] */
} im_job;

static void im_item(void *ctx, int t, int mode)
{
    im_job *j = ctx;
    const double a = j->p->push_nm;
    const int P2 = j->p->pupil_px * j->p->pupil_px, ns = 2 * j->n_valid;
    double *opd = j->opd[t];
    float *fp = j->frame_plus[t], *fm = j->frame_minus[t], *sa = j->tmp_a[t], *sb = j->tmp_b[t];
    memset(opd, 0, (size_t)P2 * sizeof *opd);
    for (int k = 0; k < j->n_pup; k++) opd[j->pupil_idx[k]] = a * j->modes[(size_t)mode * j->n_pup + k];
    pwfs_pyramid_frame(j->py, j->work[t], opd, fp);
    for (int k = 0; k < j->n_pup; k++) opd[j->pupil_idx[k]] = -opd[j->pupil_idx[k]];
    pwfs_pyramid_frame(j->py, j->work[t], opd, fm);
    pwfs_slopes(j->valid, j->n_valid, fp, j->ref_slopes, sa);
    pwfs_slopes(j->valid, j->n_valid, fm, j->ref_slopes, sb);
    for (int i = 0; i < ns; i++)
        j->D_slopes[(size_t)i * j->n_modes + mode] = (float)(((double)sa[i] - sb[i]) / (2 * a));
    /* dI(+a) - dI(-a): the reference cancels, only the normalisations matter. */
    double tp = 0, tm = 0;
    for (int i = 0; i < j->n_pix; i++) tp += fp[i], tm += fm[i];
    for (int i = 0; i < j->n_pix; i++)
        j->D_frame[(size_t)i * j->n_modes + mode] = (float)((fp[i] / tp - fm[i] / tm) / (2 * a));
}

static int up_to_date(const char *dir, const char *id)
{
    static const char *FILES[] = {"pupil.npy", "kl_modes.npy", "kl_variances.npy",
                                  "reference_frame.npy", "pupil_footprint.npy", "valid_pixels.npy",
                                  "reference_slopes.npy", "interaction_slopes.npy",
                                  "reconstructor_slopes.npy", "interaction_frame.npy",
                                  "reconstructor_frame.npy", "svd_slopes.npy", "svd_frame.npy"};
    char path[4400], err[256], have[17];
    for (size_t i = 0; i < sizeof FILES / sizeof FILES[0]; i++) {
        pwfs_path(path, sizeof path, dir, FILES[i]);
        if (!pwfs_is_file(path)) return 0;
    }
    pwfs_path(path, sizeof path, dir, "metadata.json");
    char *json = pwfs_read_text(path, err, sizeof err);
    if (!json) return 0;
    int same = pwfs_json_string(json, "calibration_id", have, sizeof have) == 0 && !strcmp(have, id);
    free(json);
    return same;
}

/* The sub-band wavelengths (lambdas = 1) or their modulation point counts, comma-separated. */
static void write_band_list(FILE *f, const pwfs_pyramid *py, int lambdas)
{
    for (int k = 0; k < pwfs_pyramid_n_lambda(py); k++) {
        if (lambdas)
            fprintf(f, "%s%.6g", k ? ", " : "", pwfs_pyramid_lambda_nm(py, k));
        else
            fprintf(f, "%s%d", k ? ", " : "", pwfs_pyramid_n_points(py, k));
    }
}

int pwfs_cmd_calibrate(int argc, char **argv)
{
    char err[512];
    pwfs_params p;
    pwfs_params_default(&p);
    const char *out = NULL;
    long threads = pwfs_default_threads();
    int force = 0;
    for (int i = 0; i < argc; i++) {
        const char *a = argv[i];
        if (!strcmp(a, "--force")) {
            force = 1;
            continue;
        }
        if (strncmp(a, "--", 2) != 0 || i + 1 >= argc) {
            fprintf(stderr, "pwfs-sim calibrate: unexpected argument '%s'\n", a);
            return 2;
        }
        const char *v = argv[++i];
        if (!strcmp(a, "--out")) {
            out = v;
        } else if (!strcmp(a, "--threads")) {
            if (pwfs_parse_int(a, v, 1, 64, &threads, err, sizeof err)) goto bad;
        } else {
            int rc = pwfs_params_set(&p, a + 2, v, err, sizeof err);
            if (rc < 0) goto bad;
            if (rc == 0) {
                snprintf(err, sizeof err, "unknown option '%s'", a);
                goto bad;
            }
        }
    }
    if (!out) {
        snprintf(err, sizeof err, "--out DIR is required");
        goto bad;
    }
    if (pwfs_params_validate(&p, err, sizeof err)) goto bad;

    char id[17];
    pwfs_calibration_id(&p, id);
    if (!force && up_to_date(out, id)) {
        fprintf(stderr, "calibrate: %s is up to date (calibration %s)\n", out, id);
        return 0;
    }

    /* Claim the output first, so an unwritable path fails before minutes of work. */
    pwfs_outdir od;
    memset(&od, 0, sizeof od);
    if (pwfs_outdir_begin(&od, out, err, sizeof err)) {
        fprintf(stderr, "pwfs-sim calibrate: %s\n", err);
        return 1;
    }
    const double t0 = pwfs_now_s();
    const int P = p.pupil_px, P2 = P * P, H = p.detector_px, npix = H * H, nm = p.n_modes;
    int rc = 1;
    uint8_t *pupil = malloc((size_t)P2), *footprint = malloc((size_t)npix);
    int32_t *pupil_idx = malloc((size_t)P2 * sizeof *pupil_idx);
    int32_t *valid = malloc((size_t)4 * p.pupil_det_px * p.pupil_det_px * sizeof *valid);
    double *modes_d = NULL, *variances = malloc((size_t)nm * sizeof *variances), *opd0 = NULL;
    float *modes = NULL, *modes_full = NULL, *ref = malloc((size_t)npix * sizeof *ref);
    float *wide = malloc((size_t)npix * sizeof *wide), *ref_norm = malloc((size_t)npix * sizeof *ref_norm);
    float *ref_slopes = NULL, *D_s = NULL, *D_f = NULL, *R_s = NULL, *R_f = NULL;
    double *sv_s = NULL, *sv_f = NULL;
    pwfs_pyramid *py = NULL, *py_wide = NULL;
    pwfs_pyramid_work *w0 = NULL;
    im_job job;
    memset(&job, 0, sizeof job);
    if (!pupil || !footprint || !pupil_idx || !valid || !variances || !ref || !wide || !ref_norm)
        goto oom;

    const int n_pup = pwfs_pupil_mask(&p, pupil);
    pwfs_pupil_indices(&p, pupil, pupil_idx);

    /* KL modes (LAPACK/BLAS use every core here). */
    fprintf(stderr, "calibrate: KL modes (%d of them over %d pupil samples)\n", nm, n_pup);
    openblas_set_num_threads((int)threads);
    modes_d = malloc((size_t)nm * n_pup * sizeof *modes_d);
    if (!modes_d) goto oom;
    if (pwfs_kl_modes(&p, pupil, modes_d, variances, err, sizeof err)) goto fail;
    modes = malloc((size_t)nm * n_pup * sizeof *modes);
    modes_full = calloc((size_t)nm * P2, sizeof *modes_full);
    if (!modes || !modes_full) goto oom;
    for (size_t i = 0; i < (size_t)nm * n_pup; i++) modes[i] = (float)modes_d[i];
    free(modes_d);
    modes_d = NULL;
    for (int m = 0; m < nm; m++)
        for (int k = 0; k < n_pup; k++)
            modes_full[(size_t)m * P2 + pupil_idx[k]] = modes[(size_t)m * n_pup + k];
    const double t_kl = pwfs_now_s() - t0;

    /* Reference frame and valid pixels (the latter with a wide modulation: sharp pupil edges). */
    py = pwfs_pyramid_new(&p, pupil, p.mod_radius_ld, 0, err, sizeof err);
    if (!py) goto fail;
    py_wide = pwfs_pyramid_new(&p, pupil, p.valid_mod_ld, 0, err, sizeof err);
    if (!py_wide) goto fail;
    w0 = pwfs_pyramid_work_new(py_wide);
    opd0 = calloc((size_t)P2, sizeof *opd0);
    if (!w0 || !opd0) goto oom;
    pwfs_pyramid_frame(py, w0, opd0, ref);
    pwfs_pyramid_frame(py_wide, w0, opd0, wide);
    pwfs_pyramid_free(py_wide);
    py_wide = NULL;
    const int n_valid = pwfs_valid_pixels(&p, wide, valid);
    const int ns = 2 * n_valid;
    double total = 0;
    for (int i = 0; i < npix; i++) total += ref[i];
    for (int i = 0; i < npix; i++) ref_norm[i] = (float)(ref[i] / total);
    ref_slopes = malloc((size_t)ns * sizeof *ref_slopes);
    if (!ref_slopes) goto oom;
    pwfs_slopes(valid, n_valid, ref, NULL, ref_slopes);
    pwfs_pupil_footprint(&p, footprint);
    const double ref_in_pupil = pwfs_flux_fraction(footprint, ref, npix);
    fprintf(stderr, "calibrate: %d valid pixels per pupil image (%d slopes)\n", n_valid, ns);

    /* Push-pull interaction matrices, parallel over modes (one BLAS thread per worker). */
    const double t_im0 = pwfs_now_s();
    D_s = malloc((size_t)ns * nm * sizeof *D_s);
    D_f = malloc((size_t)npix * nm * sizeof *D_f);
    if (!D_s || !D_f) goto oom;
    job.p = &p;
    job.py = py;
    job.modes = modes;
    job.pupil_idx = pupil_idx;
    job.n_pup = n_pup;
    job.n_valid = n_valid;
    job.n_modes = nm;
    job.n_pix = npix;
    job.valid = valid;
    job.ref_slopes = ref_slopes;
    job.ref_norm = ref_norm;
    job.D_slopes = D_s;
    job.D_frame = D_f;
    job.work = calloc((size_t)threads, sizeof *job.work);
    job.opd = calloc((size_t)threads, sizeof *job.opd);
    job.frame_plus = calloc((size_t)threads, sizeof *job.frame_plus);
    job.frame_minus = calloc((size_t)threads, sizeof *job.frame_minus);
    job.tmp_a = calloc((size_t)threads, sizeof *job.tmp_a);
    job.tmp_b = calloc((size_t)threads, sizeof *job.tmp_b);
    if (!job.work || !job.opd || !job.frame_plus || !job.frame_minus || !job.tmp_a || !job.tmp_b)
        goto oom;
    for (int t = 0; t < threads; t++) {
        job.work[t] = pwfs_pyramid_work_new(py);
        job.opd[t] = malloc((size_t)P2 * sizeof(double));
        job.frame_plus[t] = malloc((size_t)npix * sizeof(float));
        job.frame_minus[t] = malloc((size_t)npix * sizeof(float));
        job.tmp_a[t] = malloc((size_t)ns * sizeof(float));
        job.tmp_b[t] = malloc((size_t)ns * sizeof(float));
        if (!job.work[t] || !job.opd[t] || !job.frame_plus[t] || !job.frame_minus[t] ||
            !job.tmp_a[t] || !job.tmp_b[t])
            goto oom;
    }
    if (pwfs_parallel_for(nm, (int)threads, im_item, &job, "calibrate: interaction matrix")) {
        snprintf(err, sizeof err, "could not start worker threads");
        goto fail;
    }
    const double t_im = pwfs_now_s() - t_im0;

    /* Truncated-SVD reconstructors. */
    const double t_svd0 = pwfs_now_s();
    const int ks = ns < nm ? ns : nm, kf = npix < nm ? npix : nm;
    R_s = malloc((size_t)nm * ns * sizeof *R_s);
    R_f = malloc((size_t)nm * npix * sizeof *R_f);
    sv_s = malloc((size_t)ks * sizeof *sv_s);
    sv_f = malloc((size_t)kf * sizeof *sv_f);
    if (!R_s || !R_f || !sv_s || !sv_f) goto oom;
    int kept_s = 0, kept_f = 0;
    fprintf(stderr, "calibrate: SVD of the %d x %d slopes interaction matrix\n", ns, nm);
    if (pwfs_pinv_svd(D_s, ns, nm, p.svd_rcond, R_s, sv_s, &kept_s, err, sizeof err)) goto fail;
    fprintf(stderr, "calibrate: SVD of the %d x %d frame interaction matrix\n", npix, nm);
    if (pwfs_pinv_svd(D_f, npix, nm, p.svd_rcond, R_f, sv_f, &kept_f, err, sizeof err)) goto fail;
    const double t_svd = pwfs_now_s() - t_svd0;

    /* Everything was written into the temporary directory; rename it into place at the end. */
    {
        const size_t s_pp[2] = {(size_t)P, (size_t)P}, s_hh[2] = {(size_t)H, (size_t)H};
        const size_t s_modes[3] = {(size_t)nm, (size_t)P, (size_t)P}, s_nm[1] = {(size_t)nm};
        const size_t s_valid[2] = {4, (size_t)n_valid}, s_ns[1] = {(size_t)ns};
        const size_t s_ds[2] = {(size_t)ns, (size_t)nm}, s_rs[2] = {(size_t)nm, (size_t)ns};
        const size_t s_df[2] = {(size_t)npix, (size_t)nm}, s_rf[2] = {(size_t)nm, (size_t)npix};
        const size_t s_ks[1] = {(size_t)ks}, s_kf[1] = {(size_t)kf};
        if (npy_write_in(od.tmp, "pupil.npy", NPY_U8, 2, s_pp, pupil, err, sizeof err) ||
            npy_write_in(od.tmp, "kl_modes.npy", NPY_F32, 3, s_modes, modes_full, err, sizeof err) ||
            npy_write_in(od.tmp, "kl_variances.npy", NPY_F64, 1, s_nm, variances, err, sizeof err) ||
            npy_write_in(od.tmp, "reference_frame.npy", NPY_F32, 2, s_hh, ref, err, sizeof err) ||
            npy_write_in(od.tmp, "pupil_footprint.npy", NPY_U8, 2, s_hh, footprint, err, sizeof err) ||
            npy_write_in(od.tmp, "valid_pixels.npy", NPY_I32, 2, s_valid, valid, err, sizeof err) ||
            npy_write_in(od.tmp, "reference_slopes.npy", NPY_F32, 1, s_ns, ref_slopes, err, sizeof err) ||
            npy_write_in(od.tmp, "interaction_slopes.npy", NPY_F32, 2, s_ds, D_s, err, sizeof err) ||
            npy_write_in(od.tmp, "reconstructor_slopes.npy", NPY_F32, 2, s_rs, R_s, err, sizeof err) ||
            npy_write_in(od.tmp, "interaction_frame.npy", NPY_F32, 2, s_df, D_f, err, sizeof err) ||
            npy_write_in(od.tmp, "reconstructor_frame.npy", NPY_F32, 2, s_rf, R_f, err, sizeof err) ||
            npy_write_in(od.tmp, "svd_slopes.npy", NPY_F64, 1, s_ks, sv_s, err, sizeof err) ||
            npy_write_in(od.tmp, "svd_frame.npy", NPY_F64, 1, s_kf, sv_f, err, sizeof err))
            goto fail;
    }
    {
        char path[4400];
        pwfs_path(path, sizeof path, od.tmp, "metadata.json");
        pwfs_textfile tf;
        if (pwfs_textfile_open(&tf, path, err, sizeof err)) goto fail;
        FILE *f = tf.f;
        double ref_total = 0;
        for (int i = 0; i < npix; i++) ref_total += ref[i];
        fprintf(f, "{\n  \"kind\": \"pwfs-calibration\",\n  \"format_version\": 1,\n");
        fprintf(f, "  \"calibration_id\": \"%s\",\n  \"code_version\": \"%s\",\n", id,
                pwfs_code_version());
        fprintf(f, "  \"params\": {\n");
        pwfs_params_write_json(&p, f, "    ");
        fprintf(f, "  },\n");
        fprintf(f, "  \"n_pupil_px\": %d,\n  \"n_modes\": %d,\n  \"n_valid\": %d,\n  \"n_slopes\": %d,\n",
                n_pup, nm, n_valid, ns);
        fprintf(f, "  \"n_footprint_px\": %d,\n", pwfs_pupil_footprint(&p, footprint));
        fprintf(f, "  \"detector_shape\": [%d, %d],\n  \"saturation_adu\": 65535,\n", H, H);
        fprintf(f, "  \"focal_px_per_lambda_over_d\": %.6g,\n", (double)p.fft_px / P);
        fprintf(f, "  \"wavelengths_nm\": [");
        write_band_list(f, py, 1);
        fprintf(f, "],\n  \"modulation_points\": [");
        write_band_list(f, py, 0);
        fprintf(f, "],\n  \"photons_per_frame_mag0\": %.9g,\n", pwfs_params_photons(&p, 0.0));
        fprintf(f, "  \"reference_detector_fraction\": %.9g,\n", ref_total);
        fprintf(f, "  \"reference_flux_fraction\": %.9g,\n", ref_in_pupil);
        fprintf(f, "  \"svd_slopes\": {\"kept\": %d, \"condition_number\": %.6g},\n", kept_s,
                sv_s[0] / sv_s[kept_s > 0 ? kept_s - 1 : 0]);
        fprintf(f, "  \"svd_frame\": {\"kept\": %d, \"condition_number\": %.6g},\n", kept_f,
                sv_f[0] / sv_f[kept_f > 0 ? kept_f - 1 : 0]);
        fprintf(f, "  \"timing_s\": {\"kl_modes\": %.3f, \"interaction\": %.3f, \"svd\": %.3f, "
                   "\"total\": %.3f, \"threads\": %ld}\n}\n",
                t_kl, t_im, t_svd, pwfs_now_s() - t0, threads);
        if (pwfs_textfile_commit(&tf, err, sizeof err)) goto fail;
    }
    if (pwfs_outdir_commit(&od, err, sizeof err)) goto fail;
    fprintf(stderr, "calibrate: wrote %s in %.1f s (KL %.1f s, interaction %.1f s, SVD %.1f s)\n", out,
            pwfs_now_s() - t0, t_kl, t_im, t_svd);
    rc = 0;
    goto done;
oom:
    snprintf(err, sizeof err, "out of memory");
fail:
    fprintf(stderr, "pwfs-sim calibrate: %s\n", err);
    if (od.tmp[0]) pwfs_outdir_abort(&od);
done:
    if (job.work && job.opd && job.frame_plus && job.frame_minus && job.tmp_a && job.tmp_b)
        for (int t = 0; t < threads; t++) {
            pwfs_pyramid_work_free(job.work[t]);
            free(job.opd[t]);
            free(job.frame_plus[t]);
            free(job.frame_minus[t]);
            free(job.tmp_a[t]);
            free(job.tmp_b[t]);
        }
    free(job.work), free(job.opd), free(job.frame_plus), free(job.frame_minus);
    free(job.tmp_a), free(job.tmp_b);
    pwfs_pyramid_work_free(w0);
    pwfs_pyramid_free(py);
    pwfs_pyramid_free(py_wide);
    free(pupil), free(footprint), free(pupil_idx), free(valid), free(modes_d), free(variances);
    free(opd0), free(modes), free(modes_full), free(ref), free(wide), free(ref_norm);
    free(ref_slopes), free(D_s), free(D_f), free(R_s), free(R_f), free(sv_s), free(sv_f);
    return rc;
bad:
    fprintf(stderr, "pwfs-sim calibrate: %s\n", err);
    return 2;
}
