"""pwfs_bound/optics.py (the differentiable PyTorch optics) against the C simulator.

Frames: max |torch - C| / max(C) <= 1e-4 (float64) on random maps up to 200 nm RMS, on the three
shared calibrations (reduced integer grid, non-integer grid without a field stop, the paper's grid);
float32 within 1e-3. The interaction matrix of a few modes, by the simulator's push-pull, against
interaction_frame.npy; the hand-written adjoint against autograd."""

import numpy as np
import pytest
import torch

import pwfs_numpy_optics as npo
from conftest import ROOT

from pwfs_bound.optics import PyramidOptics, photons, params_of, read_metadata

TOL64 = 1e-4
TOL32 = 1e-3
CALIBS = {"small": "calib", "frac": "calib_frac", "default": "calib_default"}


@pytest.fixture(params=list(CALIBS))
def cal(request):
    return request.getfixturevalue(CALIBS[request.param])


def rel_err(a, ref):
    a, ref = np.asarray(a, float), np.asarray(ref, float)
    return float(np.abs(a - ref).max() / np.abs(ref).max())


def test_photometry_and_geometry_follow_the_metadata(cal):
    p = params_of(read_metadata(cal.path))
    m = PyramidOptics(cal.path)
    assert abs(photons(p, 0.0) / cal.meta["photons_per_frame_mag0"] - 1) < 1e-6
    assert m.lambdas == pytest.approx(cal.meta["wavelengths_nm"])
    assert m.n_pts == cal.meta["modulation_points"]
    assert m.n_pup == cal.meta["n_pupil_px"]


def test_reference_frame_matches(cal):
    m = PyramidOptics(cal.path)
    f = m.frame_from_opd(torch.zeros(m.P, m.P, dtype=torch.float64)).numpy()
    err = rel_err(f, cal.reference_frame)
    print(f"reference frame: max rel difference {err:.2e}")
    assert err <= TOL64


@pytest.mark.parametrize("rms", [50.0, 120.0, 200.0])
def test_random_map_frame_matches_pwfs_sim(sim, cal, tmp_path, rms):
    p = cal.params
    opd = npo.phase_screen(p, np.random.default_rng(int(rms) + 11), rms)  # f^-fvalue map
    c = sim.frame(cal.path, opd, tmp_path, "--noiseless")
    m = PyramidOptics(cal.path)
    f64 = m.frame_from_opd(torch.as_tensor(opd)).numpy()
    err = rel_err(f64, c)
    print(f"{rms} nm map: float64 max rel difference {err:.2e}")
    assert err <= TOL64
    m32 = PyramidOptics(cal.path, dtype=torch.float32)
    f32 = m32.frame_from_opd(torch.as_tensor(opd)).numpy()
    assert f32.dtype == np.float32
    err32 = rel_err(f32, c)
    print(f"{rms} nm map: float32 max rel difference {err32:.2e}")
    assert err32 <= TOL32


def test_kl_coefficients_frame_matches_pwfs_sim(sim, calib, tmp_path):
    """frame_from_coeffs uses kl_modes.npy: a random combination of all modes at ~150 nm RMS."""
    n = calib.kl_modes.shape[0]
    c = np.random.default_rng(3).standard_normal(n) * 150.0 / np.sqrt(n)
    opd = np.tensordot(c, calib.kl_modes.astype(np.float64), 1)
    ref = sim.frame(calib.path, opd, tmp_path, "--noiseless")
    m = PyramidOptics(calib.path, n_modes=n)
    f = m.frame_from_coeffs(torch.as_tensor(c)[None])[0].numpy()
    assert rel_err(f, ref) <= TOL64


@pytest.mark.parametrize("name", ["calib", "calib_default"])
def test_interaction_matrix_columns_match(request, name):
    """Push-pull of modes 0, 1, 4 and the last at push_nm, in reduced intensity, vs
    interaction_frame.npy (the C push-pull differs in float32 rounding only)."""
    cal = request.getfixturevalue(name)
    p = cal.params
    n = cal.kl_modes.shape[0]
    m = PyramidOptics(cal.path, n_modes=n)
    ref = m.frame_from_opd(torch.zeros(m.P, m.P, dtype=torch.float64))
    ref = ref / ref.sum()
    a = p["push_nm"]
    for i in sorted({0, 1, 4, n - 1}):
        c = torch.zeros(2, n, dtype=torch.float64)
        c[0, i], c[1, i] = a, -a
        f = m.frame_from_coeffs(c)
        di = f / f.sum(dim=(1, 2), keepdim=True) - ref
        col = ((di[0] - di[1]) / (2 * a)).numpy().ravel()
        err = rel_err(col, cal.interaction_frame[:, i])
        print(f"{name} mode {i}: interaction column max rel difference {err:.2e}")
        assert err < 1e-3


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_adjoint_gradient_equals_autograd(calib_frac, dtype):
    m = PyramidOptics(calib_frac.path, n_modes=calib_frac.kl_modes.shape[0], dtype=dtype)
    g = torch.Generator().manual_seed(0)
    c = torch.randn(2, m.n_modes, generator=g, dtype=dtype) * 40
    w = torch.randn(2, m.det, m.det, generator=g, dtype=dtype)
    c1 = c.clone().requires_grad_()
    (m.frame_from_coeffs(c1) * w).sum().backward()
    c2 = c.clone().requires_grad_()
    (m.frame_from_pupil_opd(m.opd_from_coeffs(c2), autograd=True) * w).sum().backward()
    err = rel_err(c1.grad, c2.grad)
    assert err < (1e-10 if dtype == torch.float64 else 1e-4)
    # and both are the derivative: a central difference along a random direction (float64)
    if dtype == torch.float64:
        d = torch.randn(2, m.n_modes, generator=g, dtype=dtype)
        h = 1e-3
        fp = (m.frame_from_coeffs(c + h * d) * w).sum()
        fm = (m.frame_from_coeffs(c - h * d) * w).sum()
        fd = float((fp - fm) / (2 * h))
        assert abs(fd - float((c1.grad * d).sum())) < 1e-6 * abs(fd) + 1e-12
