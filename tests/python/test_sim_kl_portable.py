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


def test_fingerprint_survives_rounding_and_catches_a_swapped_pair(calibs, tmp_path):
    """The model's record of its basis (pwfs_codegen/fingerprint.py) matches the calibration computed with
    other BLAS kernels, and names the modes when a degenerate pair is swapped (what an eigensolver
    without the canonical rule does) or the basis is rotated inside a pair."""
    import shutil

    from pwfs_codegen.fingerprint import fingerprint, mismatch

    a, b = (calibs[c] for c in CORETYPES)
    fp = fingerprint(a, 40)
    assert mismatch(fp, b) is None
    va = load(a, "kl_variances")
    k = int(np.flatnonzero(np.abs(np.diff(va)) <= 1e-9 * va[:-1])[1])    # the pair after tip/tilt
    for edit in ("swap", "rotate"):
        bad = tmp_path / edit
        shutil.copytree(a, bad)
        m = np.load(bad / "kl_modes.npy")
        if edit == "swap":
            m[[k, k + 1]] = m[[k + 1, k]]
        else:
            c, s = np.cos(0.3), np.sin(0.3)
            m[k], m[k + 1] = c * m[k] + s * m[k + 1], -s * m[k] + c * m[k + 1]
        np.save(bad / "kl_modes.npy", m)
        why = mismatch(fp, bad)
        print(edit, why)
        assert why is not None and f"KL modes {k}, {k + 1} (2 of 40)" in why


def test_codegen_refuses_a_calibration_the_model_was_not_trained_on(calibs, tmp_path):
    import json
    import shutil
    import subprocess
    import sys

    from pwfs_codegen.fingerprint import fingerprint
    from pwfs_codegen.random_model import write_model
    from conftest import ROOT

    a = calibs[CORETYPES[0]]
    model = tmp_path / "model"
    write_model(str(model), seed=3, layout="quadrants", channels=4, blocks=1, n_modes=40, calib=str(a))
    man = json.loads((model / "manifest.json").read_text())
    man["calibration_fingerprint"] = fingerprint(a, 40)
    (model / "manifest.json").write_text(json.dumps(man))
    gen = lambda calib, out: subprocess.run(  # noqa: E731
        [sys.executable, "-m", "pwfs_codegen", "generate", "--model", model, "--calib", calib, "--out", out],
        cwd=ROOT, capture_output=True, text=True)
    r = gen(calibs[CORETYPES[1]], tmp_path / "ok")
    assert r.returncode == 0, r.stderr
    bad = tmp_path / "other"
    shutil.copytree(a, bad)
    m = np.load(bad / "kl_modes.npy")
    m[[4, 5]] = m[[5, 4]]
    np.save(bad / "kl_modes.npy", m)
    r = gen(bad, tmp_path / "refused")
    print(r.stderr)
    assert r.returncode != 0
    assert len(r.stderr.strip().splitlines()) == 1
    assert "not the calibration" in r.stderr and "KL modes 4, 5" in r.stderr
    assert not (tmp_path / "refused").exists() or not any((tmp_path / "refused").iterdir())
