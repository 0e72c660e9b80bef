/* KL modes by double diagonalisation in the space of a DM's influence functions (IFs).
 *
 * Why this route: the KL modes of the turbulence restricted to a finite, controllable space are the
 * eigenvectors of the turbulence covariance expressed in an orthonormal basis of that space. The
 * IF space is whitened first (geometric covariance), then the turbulence covariance is diagonalised
 * in the whitened coordinates.
 *
 * Why the IFs are kept compact (never a dense n_pup x n_act matrix): at the defaults that matrix is
 * ~470 MB, and every product with it is a large dgemm. Each Gaussian IF is truncated to a box
 * where it exceeds IF_TRUNC of its peak, so A^T A, A^T (Cphi A) and the final A W are sparse
 * products; piston removal, which would make every column dense, is applied exactly as rank-one
 * corrections (see turbulence_covariance). The turbulence part still needs one FFT convolution per
 * IF, which dominates the run time. */
#include "kl_modes.h"

#include <cblas.h>
#include <fftw3.h>
#include <lapacke.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* IF values below this fraction of the peak are dropped: far below double-precision noise on the
 * covariances, and it bounds each IF to a few pitches. */
#define IF_TRUNC 1e-12
/* Whitening: directions of the IF space whose geometric variance is below this fraction of the
 * largest are numerically unsupported (e.g. an IF combination that is almost piston). */
#define GEOM_RCOND 1e-10
/* Von Karman phase PSD coefficient, rad^2 m^(-5/3) at the wavelength where r0 is given. */
#define VK_COEF 0.0229
/* Samples within this relative distance of the largest |value| count as tied for the sign rule,
 * so symmetric modes get the same sign whatever the rounding of the linear algebra. */
#define SIGN_TIE_RTOL 1e-6

typedef struct {
    int r0, c0, h, w; /* box on the pupil_px grid: rows [r0, r0+h), cols [c0, c0+w) */
    size_t off;       /* start of its h*w values (row-major, 0 outside the pupil) in the value pool */
    double mean;      /* mean over the pupil samples (the piston it carries) */
} if_box;

typedef struct {
    int n_act;
    if_box *box;
    double *val; /* pool of all box values */
} if_set;

static void set_err(char *err, size_t errlen, const char *msg)
{
    if (err && errlen) snprintf(err, errlen, "%s", msg);
}

static void free_ifs(if_set *s)
{
    free(s->box);
    free(s->val);
    s->box = NULL;
    s->val = NULL;
}

/* Actuator rule: the square grid of dm_act_across x dm_act_across actuators spans D with pitch
 * D / (dm_act_across - 1), centred on the pupil centre. An actuator is kept when its centre radius
 * rho satisfies obstruction/2 - pitch/2 <= rho <= D/2 + pitch/2: the actuators just outside either
 * edge still shape the wavefront there, those further out (or deep inside the obstruction) only
 * touch the pupil with their tails and would be badly conditioned. An actuator whose truncated IF
 * misses every pupil sample is dropped as well. */
typedef struct {
    int P;
    double dx_m, pitch_m, log_c, trunc_m, r_out2, r_in2, half_span;
} dm_geom;

static dm_geom dm_geometry(const pwfs_params *p)
{
    dm_geom g;
    g.P = p->pupil_px;
    g.dx_m = p->diameter_m / p->pupil_px;
    g.pitch_m = p->diameter_m / (p->dm_act_across - 1);
    g.log_c = log(p->dm_coupling); /* IF = exp(log_c (r / pitch)^2) */
    g.trunc_m = g.pitch_m * sqrt(log(IF_TRUNC) / g.log_c);
    const double r_out = 0.5 * p->diameter_m + 0.5 * g.pitch_m;
    const double r_in = 0.5 * p->obstruction_m - 0.5 * g.pitch_m;
    /* The slack keeps actuators that sit exactly on a bound (by symmetry) in or out together. */
    g.r_out2 = r_out * r_out * (1 + 1e-12);
    g.r_in2 = r_in > 0 ? r_in * r_in * (1 - 1e-12) : -1.0;
    g.half_span = 0.5 * (p->dm_act_across - 1);
    return g;
}

/* Box of actuator (i, j) on the pupil grid, clipped; returns 0 if the actuator is not kept or its
 * box is empty. */
static int actuator_box(const dm_geom *g, int i, int j, double *xa, double *ya, int *r0, int *r1,
                        int *c0, int *c1)
{
    /* (i - (N-1)/2) is exact, so mirror actuators get exactly opposite coordinates. */
    *ya = (i - g->half_span) * g->pitch_m;
    *xa = (j - g->half_span) * g->pitch_m;
    const double rho2 = *xa * *xa + *ya * *ya;
    if (rho2 > g->r_out2 || rho2 < g->r_in2) return 0;
    const int P = g->P;
    /* Sample (r, c) is centred at x = (c + 0.5 - P/2) dx. */
    *c0 = (int)ceil((*xa - g->trunc_m) / g->dx_m + 0.5 * P - 0.5);
    *c1 = (int)floor((*xa + g->trunc_m) / g->dx_m + 0.5 * P - 0.5);
    *r0 = (int)ceil((*ya - g->trunc_m) / g->dx_m + 0.5 * P - 0.5);
    *r1 = (int)floor((*ya + g->trunc_m) / g->dx_m + 0.5 * P - 0.5);
    if (*c0 < 0) *c0 = 0;
    if (*r0 < 0) *r0 = 0;
    if (*c1 > P - 1) *c1 = P - 1;
    if (*r1 > P - 1) *r1 = P - 1;
    return *c1 >= *c0 && *r1 >= *r0;
}

static int build_ifs(const pwfs_params *p, const uint8_t *mask, int n_pup, if_set *s, char *err,
                     size_t errlen)
{
    const int P = p->pupil_px, N = p->dm_act_across;
    const dm_geom g = dm_geometry(p);
    double xa, ya;
    int r0, r1, c0, c1;
    size_t pool = 0;
    for (int i = 0; i < N; i++)
        for (int j = 0; j < N; j++)
            if (actuator_box(&g, i, j, &xa, &ya, &r0, &r1, &c0, &c1))
                pool += (size_t)(r1 - r0 + 1) * (c1 - c0 + 1);
    s->box = malloc((size_t)N * N * sizeof *s->box);
    s->val = malloc((pool ? pool : 1) * sizeof *s->val);
    double *gx = malloc((size_t)P * sizeof *gx), *gy = malloc((size_t)P * sizeof *gy);
    if (!s->box || !s->val || !gx || !gy) {
        free(gx);
        free(gy);
        free_ifs(s);
        set_err(err, errlen, "kl_modes: out of memory for the influence functions");
        return -1;
    }
    int n_act = 0;
    size_t off = 0;
    for (int i = 0; i < N; i++)
        for (int j = 0; j < N; j++) {
            if (!actuator_box(&g, i, j, &xa, &ya, &r0, &r1, &c0, &c1)) continue;
            const int h = r1 - r0 + 1, w = c1 - c0 + 1;
            for (int c = c0; c <= c1; c++) {
                const double d = ((c + 0.5 - 0.5 * P) * g.dx_m - xa) / g.pitch_m;
                gx[c - c0] = exp(g.log_c * d * d);
            }
            for (int r = r0; r <= r1; r++) {
                const double d = ((r + 0.5 - 0.5 * P) * g.dx_m - ya) / g.pitch_m;
                gy[r - r0] = exp(g.log_c * d * d);
            }
            double *v = s->val + off, sum = 0;
            int any = 0;
            for (int r = 0; r < h; r++)
                for (int c = 0; c < w; c++) {
                    const int in = mask[(size_t)(r0 + r) * P + c0 + c] != 0;
                    const double x = in ? gy[r] * gx[c] : 0.0;
                    v[r * w + c] = x;
                    sum += x;
                    any |= in;
                }
            if (!any) continue;
            if_box *b = &s->box[n_act++];
            b->r0 = r0;
            b->c0 = c0;
            b->h = h;
            b->w = w;
            b->off = off;
            b->mean = sum / n_pup;
            off += (size_t)h * w;
        }
    free(gx);
    free(gy);
    s->n_act = n_act;
    return 0;
}

/* Geometric covariance of the piston-removed IFs, G = A^T A / n_pup (full symmetric, row-major).
 * For piston-removed columns a = a~ - mean, a_i.a_j = a~_i.a~_j - n_pup mean_i mean_j, and
 * a~_i.a~_j is non-zero only where the boxes overlap. */
static void geometric_covariance(const if_set *s, int n_pup, double *G)
{
    const int n = s->n_act;
    for (int i = 0; i < n; i++) {
        const if_box *a = &s->box[i];
        for (int j = i; j < n; j++) {
            const if_box *b = &s->box[j];
            const int r0 = a->r0 > b->r0 ? a->r0 : b->r0;
            const int c0 = a->c0 > b->c0 ? a->c0 : b->c0;
            const int r1 = a->r0 + a->h < b->r0 + b->h ? a->r0 + a->h : b->r0 + b->h;
            const int c1 = a->c0 + a->w < b->c0 + b->w ? a->c0 + a->w : b->c0 + b->w;
            double dot = 0;
            for (int r = r0; r < r1; r++) {
                const double *va = s->val + a->off + (size_t)(r - a->r0) * a->w - a->c0;
                const double *vb = s->val + b->off + (size_t)(r - b->r0) * b->w - b->c0;
                for (int c = c0; c < c1; c++) dot += va[c] * vb[c];
            }
            const double g = (dot - n_pup * a->mean * b->mean) / n_pup;
            G[(size_t)i * n + j] = g;
            G[(size_t)j * n + i] = g;
        }
    }
}

/* Dot product of IF a's box with a field on the M x M FFT grid (pupil in its top-left corner). */
static double box_dot(const if_set *s, const if_box *a, const double *field, int M)
{
    double dot = 0;
    for (int r = 0; r < a->h; r++) {
        const double *v = s->val + a->off + (size_t)r * a->w;
        const double *f = field + (size_t)(a->r0 + r) * M + a->c0;
        for (int c = 0; c < a->w; c++) dot += v[c] * f[c];
    }
    return dot;
}

/* fftw_complex is double[2] or double _Complex depending on whether <complex.h> (pulled in by
 * lapacke.h) came first; both have the (re, im) double layout FFTW guarantees. */
static void apply_filter(fftw_complex *spec, const double *filt, size_t n_spec)
{
    double *z = (double *)spec;
    for (size_t k = 0; k < n_spec; k++) {
        z[2 * k] *= filt[k];
        z[2 * k + 1] *= filt[k];
    }
}

/* Turbulence covariance of the piston-removed IFs, C = A^T Cphi A (rad^2, full symmetric,
 * row-major), Cphi the von Karman phase covariance between pupil samples.
 *
 * Cphi x is a circular convolution on an M = kl_oversample * pupil_px grid with the pupil in its
 * corner; M >= 2 pupil_px - 1 so displacements within the pupil never wrap. With the covariance
 * function c = df^2 IDFT(PSD) (the discretised Wiener-Khinchin integral, df = 1 / (M dx)),
 * c (*) x = IDFT(df^2 PSD DFT(x)) with FFTW's unnormalised transforms.
 * PSD(0) = 0 leaves the covariance defined only up to a constant; the piston-free columns of A
 * annihilate any constant, so the variances do not depend on it.
 *
 * Piston: with a = a~ - mean 1 and u = Cphi 1_pupil, s = 1^T u, w_i = a~_i^T u,
 *   C = A~^T Cphi A~ - mean w^T - w mean^T + s mean mean^T,
 * so only the compact a~ need the convolution and the dot products stay box-sized. */
static int turbulence_covariance(const pwfs_params *p, const uint8_t *mask, const if_set *s,
                                 double *C, char *err, size_t errlen)
{
    const int P = p->pupil_px, M = p->kl_oversample * p->pupil_px, Mh = M / 2 + 1;
    const int n = s->n_act;
    const double dx_m = p->diameter_m / P;
    const double df_per_m = 1.0 / (M * dx_m);
    const double r0_m = 1.0;
    double *grid = fftw_malloc(sizeof(double) * (size_t)M * M);
    fftw_complex *spec = fftw_malloc(sizeof(fftw_complex) * (size_t)M * Mh);
    double *filt = malloc(sizeof(double) * (size_t)M * Mh);
    double *w = malloc(sizeof(double) * (size_t)n);
    if (!grid || !spec || !filt || !w) {
        fftw_free(grid);
        fftw_free(spec);
        free(filt);
        free(w);
        set_err(err, errlen, "kl_modes: out of memory for the turbulence covariance");
        return -1;
    }
    /* ESTIMATE: plans (hence rounding) do not depend on timing, so runs are reproducible. */
    fftw_plan fwd = fftw_plan_dft_r2c_2d(M, M, grid, spec, FFTW_ESTIMATE);
    fftw_plan bwd = fftw_plan_dft_c2r_2d(M, M, spec, grid, FFTW_ESTIMATE);
    if (!fwd || !bwd) {
        if (fwd) fftw_destroy_plan(fwd);
        if (bwd) fftw_destroy_plan(bwd);
        fftw_free(grid);
        fftw_free(spec);
        free(filt);
        free(w);
        set_err(err, errlen, "kl_modes: FFTW could not plan the covariance transforms");
        return -1;
    }
    const double coef = VK_COEF * pow(r0_m, -5.0 / 3.0) * df_per_m * df_per_m;
    const double inv_L0_2 = 1.0 / (p->L0_m * p->L0_m);
    for (int ky = 0; ky < M; ky++) {
        const double fy = (ky <= M / 2 ? ky : ky - M) * df_per_m;
        for (int kx = 0; kx < Mh; kx++) {
            const double fx = kx * df_per_m;
            filt[(size_t)ky * Mh + kx] =
                (ky == 0 && kx == 0) ? 0.0 : coef * pow(fx * fx + fy * fy + inv_L0_2, -11.0 / 6.0);
        }
    }
    const size_t n_spec = (size_t)M * Mh;

    /* u = Cphi 1_pupil: w_i and s. */
    memset(grid, 0, sizeof(double) * (size_t)M * M);
    for (int r = 0; r < P; r++)
        for (int c = 0; c < P; c++) grid[(size_t)r * M + c] = mask[(size_t)r * P + c] ? 1.0 : 0.0;
    fftw_execute(fwd);
    apply_filter(spec, filt, n_spec);
    fftw_execute(bwd);
    double s_tot = 0;
    for (int r = 0; r < P; r++)
        for (int c = 0; c < P; c++)
            if (mask[(size_t)r * P + c]) s_tot += grid[(size_t)r * M + c];
    for (int i = 0; i < n; i++) w[i] = box_dot(s, &s->box[i], grid, M);

    /* A~^T Cphi A~, one convolution per IF; the grid is zero outside the current box before each
     * forward transform (c2r overwrote it, so it is cleared whole). */
    for (int j = 0; j < n; j++) {
        const if_box *b = &s->box[j];
        memset(grid, 0, sizeof(double) * (size_t)M * M);
        for (int r = 0; r < b->h; r++)
            memcpy(grid + (size_t)(b->r0 + r) * M + b->c0, s->val + b->off + (size_t)r * b->w,
                   sizeof(double) * (size_t)b->w);
        fftw_execute(fwd);
        apply_filter(spec, filt, n_spec);
        fftw_execute(bwd);
        for (int i = 0; i <= j; i++) {
            const if_box *a = &s->box[i];
            const double cij = box_dot(s, a, grid, M) - a->mean * w[j] - w[i] * b->mean +
                               s_tot * a->mean * b->mean;
            C[(size_t)i * n + j] = cij;
            C[(size_t)j * n + i] = cij;
        }
    }
    fftw_destroy_plan(fwd);
    fftw_destroy_plan(bwd);
    fftw_free(grid);
    fftw_free(spec);
    free(filt);
    free(w);
    return 0;
}

/* Canonical basis of each degenerate eigenspace.
 *
 * Why: the pupil, the actuator grid and the sampling are all symmetric under the square's group
 * (x and y mirrors, the x<->y swap), so every KL mode of odd azimuthal order comes in an exactly
 * degenerate pair (the 2-D representation of that group), tip/tilt being only the first. An
 * eigensolver returns an arbitrary order and rotation inside such a pair, and which one can change
 * with the BLAS/LAPACK build or its CPU kernels: a network trained on one machine's basis would
 * read the wrong modes on another's.
 *
 * Rule: eigenvalues within DEGEN_RTOL of their neighbour form a cluster. Inside a cluster the
 * modes are replaced by the eigenvectors of Q = Rx + Ry / 2 + (r^2 / r_max^2) / 10 restricted to
 * the cluster (Rx, Ry: the x and y mirrors of the pupil grid; r^2: the squared radius, which
 * commutes with both), in increasing order of Q. Each mode of a pair is then a mirror eigenvector:
 * Q ~ -1/2 for the mode odd in x and even in y (x-tilt, coma along x, ...), +1/2 for the mode even
 * in x and odd in y, so the x member comes first. The mirror eigenvalues (+-1, +-1/2) are a unit
 * apart, so the result is fixed by the geometry to rounding; the r^2 term only splits modes of the
 * same mirror parities (an accidental degeneracy, not seen at the defaults). Signs are fixed
 * afterwards by finish_mode. The cluster's variances keep their sorted order, so the
 * non-increasing contract holds (they differ by rounding). */
#define DEGEN_RTOL 1e-9
#define DEGEN_MAX 8

/* (1/n_pup) sum_k a[k] (Op b)[k] for the mirror maps and the radius weight. */
static double mirror_dot(const double *a, const double *b, const int *perm, int n_pup)
{
    double s = 0;
    for (int k = 0; k < n_pup; k++) s += a[k] * b[perm[k]];
    return s / n_pup;
}

static int canonicalise_degenerate(const pwfs_params *p, const uint8_t *mask, int n_pup,
                                   int n_modes, double *modes, const double *variances)
{
    const int P = p->pupil_px;
    int *idx = malloc((size_t)P * P * sizeof *idx);
    int *px = malloc((size_t)n_pup * sizeof *px), *py = malloc((size_t)n_pup * sizeof *py);
    double *r2 = malloc((size_t)n_pup * sizeof *r2);
    double *tmp = malloc((size_t)DEGEN_MAX * n_pup * sizeof *tmp);
    if (!idx || !px || !py || !r2 || !tmp) {
        free(idx);
        free(px);
        free(py);
        free(r2);
        free(tmp);
        return -1;
    }
    int k = 0;
    double r2max = 0;
    for (int r = 0; r < P; r++)
        for (int c = 0; c < P; c++) {
            idx[(size_t)r * P + c] = mask[(size_t)r * P + c] ? k++ : -1;
        }
    k = 0;
    for (int r = 0; r < P; r++)
        for (int c = 0; c < P; c++) {
            if (!mask[(size_t)r * P + c]) continue;
            /* The pupil is mirror-symmetric on this grid (pupil.c), so both partners exist. */
            px[k] = idx[(size_t)r * P + (P - 1 - c)];
            py[k] = idx[(size_t)(P - 1 - r) * P + c];
            const double x = c + 0.5 - 0.5 * P, y = r + 0.5 - 0.5 * P;
            r2[k] = x * x + y * y;
            if (r2[k] > r2max) r2max = r2[k];
            k++;
        }
    int rc = 0;
    for (k = 0; k < n_pup; k++)
        if (px[k] < 0 || py[k] < 0) rc = -2; /* asymmetric pupil: nothing to canonicalise */
    for (int i0 = 0; rc == 0 && i0 < n_modes;) {
        int i1 = i0 + 1;
        while (i1 < n_modes && i1 - i0 < DEGEN_MAX &&
               fabs(variances[i1 - 1] - variances[i1]) <= DEGEN_RTOL * fabs(variances[i1 - 1]))
            i1++;
        const int n = i1 - i0;
        if (n >= 2) {
            double q[DEGEN_MAX * DEGEN_MAX], w[DEGEN_MAX];
            double *m = modes + (size_t)i0 * n_pup;
            for (int a = 0; a < n; a++)
                for (int b = a; b < n; b++) {
                    const double *ma = m + (size_t)a * n_pup, *mb = m + (size_t)b * n_pup;
                    double rr = 0;
                    for (int t = 0; t < n_pup; t++) rr += ma[t] * r2[t] * mb[t];
                    /* The mirrors are orthogonal involutions: symmetric operators, so the
                     * average of the two orders is exact up to rounding. */
                    const double qab = 0.5 * (mirror_dot(ma, mb, px, n_pup) + mirror_dot(mb, ma, px, n_pup)) +
                                       0.25 * (mirror_dot(ma, mb, py, n_pup) + mirror_dot(mb, ma, py, n_pup)) +
                                       0.1 * rr / (n_pup * r2max);
                    q[a * n + b] = qab;
                    q[b * n + a] = qab;
                }
            /* dsyev: ascending eigenvalues; the eigenvectors (columns) mix the cluster's modes. */
            if (LAPACKE_dsyev(LAPACK_ROW_MAJOR, 'V', 'U', n, q, n, w) != 0) {
                rc = -1;
                break;
            }
            for (int j = 0; j < n; j++)
                for (int t = 0; t < n_pup; t++) {
                    double s = 0;
                    for (int a = 0; a < n; a++) s += q[a * n + j] * m[(size_t)a * n_pup + t];
                    tmp[(size_t)j * n_pup + t] = s;
                }
            memcpy(m, tmp, (size_t)n * n_pup * sizeof *m);
        }
        i0 = i1;
    }
    free(idx);
    free(px);
    free(py);
    free(r2);
    free(tmp);
    return rc == -2 ? 0 : rc;
}

/* Zero mean, unit RMS, sign rule of the header. The modes are already orthonormal to rounding;
 * the variances are left as the eigenvalues, since rescaling them by the (1 +- 1e-13) RMS could
 * swap the order of degenerate pairs. */
static void finish_mode(double *m, int n_pup)
{
    double mean = 0;
    for (int k = 0; k < n_pup; k++) mean += m[k];
    mean /= n_pup;
    double ms = 0, amax = 0;
    for (int k = 0; k < n_pup; k++) {
        m[k] -= mean;
        ms += m[k] * m[k];
        if (fabs(m[k]) > amax) amax = fabs(m[k]);
    }
    ms /= n_pup;
    const double scale = ms > 0 ? 1.0 / sqrt(ms) : 1.0;
    double sign = 1.0;
    for (int k = 0; k < n_pup; k++)
        if (fabs(m[k]) >= (1 - SIGN_TIE_RTOL) * amax) {
            sign = m[k] < 0 ? -1.0 : 1.0;
            break;
        }
    for (int k = 0; k < n_pup; k++) m[k] *= sign * scale;
}

int pwfs_kl_modes(const pwfs_params *p, const uint8_t *mask, double *modes, double *variances,
                  char *err, size_t errlen)
{
    if (!p || !mask || !modes || !variances) {
        set_err(err, errlen, "kl_modes: null argument");
        return -1;
    }
    const int P = p->pupil_px, n_modes = p->n_modes;
    if (P < 2 || p->dm_act_across < 2 || n_modes < 1 || !(p->dm_coupling > 0 && p->dm_coupling < 1) ||
        !(p->L0_m > 0) || !(p->diameter_m > 0)) {
        set_err(err, errlen, "kl_modes: invalid pupil_px, dm_act_across, n_modes, dm_coupling, "
                             "L0_m or diameter_m");
        return -1;
    }
    if (p->kl_oversample < 2) {
        set_err(err, errlen, "kl_modes: kl_oversample must be >= 2 so the covariance does not wrap");
        return -1;
    }
    int n_pup = 0;
    for (size_t k = 0; k < (size_t)P * P; k++) n_pup += mask[k] != 0;
    if (n_pup == 0) {
        set_err(err, errlen, "kl_modes: empty pupil mask");
        return -1;
    }

    if_set ifs = {0, NULL, NULL};
    if (build_ifs(p, mask, n_pup, &ifs, err, errlen)) return -1;
    const int n_act = ifs.n_act;
    char msg[256];
    if (n_act < n_modes) {
        snprintf(msg, sizeof msg,
                 "kl_modes: n_modes = %d exceeds the %d influence functions of the "
                 "%d x %d DM; lower n_modes or raise dm_act_across",
                 n_modes, n_act, p->dm_act_across, p->dm_act_across);
        set_err(err, errlen, msg);
        free_ifs(&ifs);
        return -1;
    }

    const size_t nn = (size_t)n_act * n_act;
    int rc = -1;
    double *G = malloc(nn * sizeof *G);        /* geometric covariance, then its eigenvectors */
    double *lam = malloc((size_t)n_act * sizeof *lam);
    double *B = malloc(nn * sizeof *B);        /* whitening, n_act x n_keep */
    double *C = NULL, *T = NULL, *Vsel = NULL, *W = NULL, *img = NULL;
    int *pix = NULL;
    if (!G || !lam || !B) goto oom;

    geometric_covariance(&ifs, n_pup, G);
    if (LAPACKE_dsyevd(LAPACK_ROW_MAJOR, 'V', 'U', n_act, G, n_act, lam) != 0) {
        set_err(err, errlen, "kl_modes: eigendecomposition of the geometric covariance failed");
        goto done;
    }
    /* dsyevd: ascending eigenvalues, eigenvectors in the columns of G. */
    const double lam_max = lam[n_act - 1];
    int first = 0;
    while (first < n_act && !(lam[first] > GEOM_RCOND * lam_max)) first++;
    const int n_keep = n_act - first;
    if (n_keep < n_modes) {
        snprintf(msg, sizeof msg,
                 "kl_modes: n_modes = %d exceeds the %d modes the %d x %d DM's influence "
                 "functions support; lower n_modes or raise dm_act_across",
                 n_modes, n_keep, p->dm_act_across, p->dm_act_across);
        set_err(err, errlen, msg);
        goto done;
    }
    /* B = U Lambda^-1/2: the columns of A B are orthonormal under mean_pupil. */
    for (int i = 0; i < n_act; i++)
        for (int k = 0; k < n_keep; k++)
            B[(size_t)i * n_keep + k] = G[(size_t)i * n_act + first + k] / sqrt(lam[first + k]);
    free(G);
    G = NULL;

    C = malloc(nn * sizeof *C);
    if (!C) goto oom;
    if (turbulence_covariance(p, mask, &ifs, C, err, errlen)) goto done;

    /* Coefficients are c = mean_pupil(m phi) = (1/n_pup) (A B v)^T phi, so their covariance in the
     * whitened coordinates is B^T C B / n_pup^2. */
    T = malloc((size_t)n_act * n_keep * sizeof *T);
    if (!T) goto oom;
    cblas_dsymm(CblasRowMajor, CblasLeft, CblasUpper, n_act, n_keep, 1.0, C, n_act, B, n_keep, 0.0,
                T, n_keep);
    const double inv_n2 = 1.0 / ((double)n_pup * n_pup);
    /* C' (n_keep x n_keep) reuses C's storage. */
    cblas_dgemm(CblasRowMajor, CblasTrans, CblasNoTrans, n_keep, n_keep, n_act, inv_n2, B, n_keep,
                T, n_keep, 0.0, C, n_keep);
    free(T);
    T = NULL;
    if (LAPACKE_dsyevd(LAPACK_ROW_MAJOR, 'V', 'U', n_keep, C, n_keep, lam) != 0) {
        set_err(err, errlen, "kl_modes: eigendecomposition of the turbulence covariance failed");
        goto done;
    }
    /* Largest first: column n_keep-1-i of the eigenvectors is mode i. */
    Vsel = malloc((size_t)n_keep * n_modes * sizeof *Vsel);
    if (!Vsel) goto oom;
    for (int k = 0; k < n_keep; k++)
        for (int i = 0; i < n_modes; i++)
            Vsel[(size_t)k * n_modes + i] = C[(size_t)k * n_keep + (n_keep - 1 - i)];
    for (int i = 0; i < n_modes; i++) variances[i] = lam[n_keep - 1 - i];
    free(C);
    C = NULL;
    /* W^T = (B Vsel)^T, n_modes x n_act, so each mode's actuator weights are contiguous. */
    W = malloc((size_t)n_modes * n_act * sizeof *W);
    if (!W) goto oom;
    cblas_dgemm(CblasRowMajor, CblasTrans, CblasTrans, n_modes, n_act, n_keep, 1.0, Vsel, n_modes,
                B, n_keep, 0.0, W, n_act);
    free(Vsel);
    Vsel = NULL;
    free(B);
    B = NULL;

    /* modes = A~ W - 1 (mean^T W): sum the boxes on an image, gather the pupil; the piston is
     * removed from the gathered values directly in finish_mode. */
    img = malloc((size_t)P * P * sizeof *img);
    pix = malloc((size_t)n_pup * sizeof *pix);
    if (!img || !pix) goto oom;
    {
        int k = 0;
        for (int q = 0; q < P * P; q++)
            if (mask[q]) pix[k++] = q;
    }
    for (int i = 0; i < n_modes; i++) {
        memset(img, 0, (size_t)P * P * sizeof *img);
        const double *wi = W + (size_t)i * n_act;
        for (int a = 0; a < n_act; a++) {
            const if_box *b = &ifs.box[a];
            const double wa = wi[a];
            for (int r = 0; r < b->h; r++) {
                const double *v = ifs.val + b->off + (size_t)r * b->w;
                double *o = img + (size_t)(b->r0 + r) * P + b->c0;
                for (int c = 0; c < b->w; c++) o[c] += wa * v[c];
            }
        }
        double *m = modes + (size_t)i * n_pup;
        for (int k = 0; k < n_pup; k++) m[k] = img[pix[k]];
    }
    if (canonicalise_degenerate(p, mask, n_pup, n_modes, modes, variances) != 0) {
        set_err(err, errlen, "kl_modes: canonicalising the degenerate eigenspaces failed");
        goto done;
    }
    for (int i = 0; i < n_modes; i++) finish_mode(modes + (size_t)i * n_pup, n_pup);
    rc = 0;
    goto done;

oom:
    set_err(err, errlen, "kl_modes: out of memory");
done:
    free(G);
    free(lam);
    free(B);
    free(C);
    free(T);
    free(Vsel);
    free(W);
    free(img);
    free(pix);
    free_ifs(&ifs);
    return rc;
}
