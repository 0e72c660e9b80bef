/* `pwfs-sim frame`: one detector frame from a given OPD map, so the optics can be held against
 * another simulator. */
#include <stdlib.h>
#include <string.h>
#include "calibration.h"
#include "commands.h"
#include "detector.h"
#include "npy.h"
#include "pyramid.h"
#include "rng.h"

int pwfs_cmd_frame(int argc, char **argv)
{
    char err[512];
    const char *calib = NULL, *phase = NULL, *out = NULL;
    int noiseless = 0, mono = 0, have_mag = 0;
    double mag = 0;
    long seed = 0;
    for (int i = 0; i < argc; i++) {
        const char *f = argv[i];
        if (!strcmp(f, "--noiseless")) {
            noiseless = 1;
            continue;
        }
        if (!strcmp(f, "--monochromatic")) {
            mono = 1;
            continue;
        }
        if (strncmp(f, "--", 2) != 0 || i + 1 >= argc) {
            snprintf(err, sizeof err, "unexpected argument '%s'", f);
            goto bad;
        }
        const char *v = argv[++i];
        if (!strcmp(f, "--calib")) {
            calib = v;
        } else if (!strcmp(f, "--phase")) {
            phase = v;
        } else if (!strcmp(f, "--out")) {
            out = v;
        } else if (!strcmp(f, "--magnitude")) {
            if (pwfs_parse_double(f, v, &mag, err, sizeof err)) goto bad;
            have_mag = 1;
        } else if (!strcmp(f, "--seed")) {
            if (pwfs_parse_int(f, v, 0, 0x7fffffffffffffffL, &seed, err, sizeof err)) goto bad;
        } else {
            snprintf(err, sizeof err, "unknown option '%s'", f);
            goto bad;
        }
    }
    if (!calib || !phase || !out) {
        snprintf(err, sizeof err, "--calib DIR, --phase OPD.npy and --out FRAME.npy are required");
        goto bad;
    }
    if (!noiseless && !have_mag) {
        snprintf(err, sizeof err, "a noisy frame needs --magnitude M (or give --noiseless)");
        goto bad;
    }
    pwfs_calibration cal;
    if (pwfs_calibration_load(calib, 0, &cal, err, sizeof err)) goto bad;
    const size_t P = (size_t)cal.p.pupil_px, npix = (size_t)cal.p.detector_px * cal.p.detector_px;
    const size_t shape[2] = {P, P};
    double *opd = NULL;
    if (npy_read_as_f64(phase, 2, shape, &opd, err, sizeof err)) {
        pwfs_calibration_free(&cal);
        goto bad;
    }
    for (size_t i = 0; i < P * P; i++)
        if (!(opd[i] == opd[i]) || opd[i] > 1e9 || opd[i] < -1e9) {
            snprintf(err, sizeof err, "%s holds a non-finite or absurd OPD value", phase);
            free(opd);
            pwfs_calibration_free(&cal);
            goto bad;
        }
    int rc = 1;
    float *frame = malloc(npix * sizeof *frame);
    uint16_t *adu = malloc(npix * sizeof *adu);
    pwfs_pyramid *py = pwfs_pyramid_new(&cal.p, cal.pupil, cal.p.mod_radius_ld, mono, err, sizeof err);
    pwfs_pyramid_work *w = py ? pwfs_pyramid_work_new(py) : NULL;
    if (!frame || !adu || !w) {
        if (py) snprintf(err, sizeof err, "out of memory");
        goto fail;
    }
    pwfs_pyramid_frame(py, w, opd, frame);
    if (have_mag) {
        const double photons = pwfs_params_photons(&cal.p, mag);
        if (noiseless) {
            for (size_t i = 0; i < npix; i++) frame[i] = (float)(photons * frame[i]);
        } else {
            pwfs_rng rng;
            pwfs_rng_init(&rng, (uint64_t)seed, 0, PWFS_STREAM_NOISE);
            pwfs_detector_expose(&cal.p, frame, (int)npix, photons, &rng, adu);
            for (size_t i = 0; i < npix; i++) frame[i] = adu[i];
        }
    }
    const size_t fshape[2] = {(size_t)cal.p.detector_px, (size_t)cal.p.detector_px};
    if (npy_write(out, NPY_F32, 2, fshape, frame, err, sizeof err)) goto fail;
    rc = 0;
    goto done;
fail:
    fprintf(stderr, "pwfs-sim frame: %s\n", err);
done:
    pwfs_pyramid_work_free(w);
    pwfs_pyramid_free(py);
    free(frame);
    free(adu);
    free(opd);
    pwfs_calibration_free(&cal);
    return rc;
bad:
    fprintf(stderr, "pwfs-sim frame: %s\n", err);
    return 2;
}
