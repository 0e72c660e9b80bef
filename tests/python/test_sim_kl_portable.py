"""The calibration is the same on every machine: the KL basis (and so every interaction matrix and
reconstructor) must not depend on which BLAS/LAPACK kernels computed it. The square grid makes every
mode of odd azimuthal order one of an exactly degenerate pair, inside which an eigensolver returns an
arbitrary rotation; sim_ref fixes it by the geometry (docs/optics.md). Two OpenBLAS kernel sets
stand in for two machines."""
import os

import numpy as np
import pytest

from conftest import THREADS, flags

# The paper's optics with a 16 x 16 DM and 60 modes: ~14 degenerate pairs, seconds to calibrate.
GEOMETRY = {"n_modes": 60, "dm_act_across": 16}
CORETYPES = ("Haswell", "Prescott")


@pytest.fixture(scope="module")
def calibs(sim, tmp_path_factory):
    out = {}
    for core in CORETYPES:
        d = tmp_path_factory.mktemp(f"calib_{core}")
        env = dict(os.environ, OPENBLAS_CORETYPE=core)
        r = sim.raw("calibrate", "--out", d, "--threads", THREADS, *flags(GEOMETRY), env=env)
        assert r.returncode == 0, r.stderr
        out[core] = d
    return out


def load(d, name):
    return np.load(d / f"{name}.npy").astype(np.float64)


def test_kl_basis_same_with_two_blas_kernel_sets(calibs):
    a, b = (load(calibs[c], "kl_modes") for c in CORETYPES)
    va, vb = (load(calibs[c], "kl_variances") for c in CORETYPES)
    pairs = int(np.sum(np.abs(np.diff(va)) <= 1e-9 * va[:-1]))
    print(f"degenerate pairs: {pairs}; max |mode difference| = {np.abs(a - b).max():.2e} (unit RMS)")
    assert pairs >= 10  # the test exercises the degenerate case, not just tip/tilt
    assert np.abs(a - b).max() <= 1e-5
    assert np.abs(va / vb - 1).max() <= 1e-9


def test_reconstructors_same_with_two_blas_kernel_sets(calibs):
    for name in ("interaction_slopes", "reconstructor_slopes", "reference_slopes"):
        a, b = (load(calibs[c], name) for c in CORETYPES)
        rel = np.abs(a - b).max() / np.abs(a).max()
        print(f"{name}: max relative difference {rel:.2e}")
        assert rel <= 1e-5, name
