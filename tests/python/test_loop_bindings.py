"""loop's ctypes bindings against the command-line tools, bit for bit: the runtime (build/lib/libpwfsrec.so)
against build/bin/pwfs-reconstruct on every path the built model has, and sim_ref's frame chain
(build/lib/libpwfsloop_sim.so) against `pwfs-sim frame`, noiseless and noisy; the noisy frames'
statistics against the photometry."""
import json
import os
import subprocess

import numpy as np
import pytest

from pwfs_loop.runtime import KERNELS, Runtime, RuntimeStatusError
from pwfs_loop.wfs import Wfs

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SO = os.path.join(ROOT, "build", "lib", "libpwfsrec.so")
SIM_SO = os.path.join(ROOT, "build", "lib", "libpwfsloop_sim.so")
CLI = os.path.join(ROOT, "build", "bin", "pwfs-reconstruct")


@pytest.fixture(scope="module")
def rt():
    for f in (SO, CLI):
        if not os.path.isfile(f):
            pytest.fail(f"{f} is missing: run `make loop` (and `make`) first")
    r = Runtime(SO)
    yield r
    r.close()


def frames_for(rt, n, seed):
    rng = np.random.default_rng(seed)
    h, w = rt.frame_shape
    return rng.integers(0, 400, (n, h, w)).astype(np.uint16)


def test_runtime_binding_is_bit_exact_with_the_cli(rt, tmp_path):
    fr = frames_for(rt, 4, 1)
    fr[2] = 0                                           # no flux
    fr[3, 5, 7] = 65535                                  # saturated
    np.save(tmp_path / "f.npy", fr)
    np.save(tmp_path / "f32.npy", fr[:2].astype(np.float32) * np.float32(0.37))
    assert "slopes" in rt.paths and "cnn" in rt.paths
    for path in rt.paths:
        r = subprocess.run([CLI, "--frames", tmp_path / "f.npy", "--out", tmp_path / "m.npy", "--path", path,
                            "--status-out", tmp_path / "s.npy"], capture_output=True, text=True)
        if r.returncode != 0 and "--path must be" in r.stderr:
            continue                                     # a path this CLI build does not name yet
        assert r.returncode == 0, r.stderr
        want, st = np.load(tmp_path / "m.npy"), np.load(tmp_path / "s.npy")
        assert list(st) == [0, 0, 11, 10]
        for i in range(2):
            got = rt.reconstruct(fr[i], path)
            assert got.dtype == np.float32 and got.shape == (rt.n_modes[path],)
            assert np.array_equal(got.view(np.uint32), want[i].view(np.uint32)), path
        out = rt.out_array(path)
        out[:] = 7.0
        for i, code in ((2, 11), (3, 10)):
            with pytest.raises(RuntimeStatusError) as e:
                rt.reconstruct(fr[i], path, out=out)
            assert e.value.status == code and e.value.status_name == rt.status_string(code)
            assert np.all(out == 7.0)                    # nothing written on error
        r = subprocess.run([CLI, "--frames", tmp_path / "f32.npy", "--out", tmp_path / "m32.npy", "--path", path],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        want32 = np.load(tmp_path / "m32.npy")
        f32 = fr[:2].astype(np.float32) * np.float32(0.37)
        for i in range(2):
            assert np.array_equal(rt.reconstruct(f32[i], path).view(np.uint32), want32[i].view(np.uint32))


def test_runtime_binding_every_kernel_set_gives_the_same_bits(rt):
    """Each kernel set the CPU runs (pwfs-reconstruct --info) gives AUTO's bits on every path; a set
    it lacks is refused at init with the status string, not run."""
    cpu = json.loads(subprocess.run([CLI, "--info"], capture_output=True, text=True, check=True).stdout)["kernels"]["cpu"]
    fr = frames_for(rt, 2, 3)
    want = {p: [rt.reconstruct(f, p).copy() for f in fr] for p in rt.paths}
    for k in sorted(set(KERNELS) - {"auto"}):
        if k not in cpu:
            with pytest.raises(RuntimeStatusError) as e:
                Runtime(SO, kernels=k)
            assert "this CPU lacks" in e.value.status_name, e.value.status_name
            continue
        r = Runtime(SO, kernels=k)
        try:
            for p in rt.paths:
                for i, f in enumerate(fr):
                    assert np.array_equal(r.reconstruct(f, p).view(np.uint32), want[p][i].view(np.uint32)), (k, p)
        finally:
            r.close()


def test_runtime_binding_refuses_what_it_would_have_to_copy(rt):
    fr = frames_for(rt, 1, 2)[0]
    with pytest.raises(TypeError):
        rt.reconstruct(fr.astype(np.int32), "slopes")
    with pytest.raises(TypeError):
        rt.reconstruct(np.asfortranarray(fr), "slopes")
    with pytest.raises(ValueError):
        rt.reconstruct(fr, "no_such_path")
    assert rt.status_string(11) == rt.lib.pwfsrec_status_string(11).decode()


def test_wfs_binding_is_bit_exact_with_pwfs_sim_frame(sim, calib, tmp_path):
    w = Wfs(calib.path, so_path=SIM_SO)
    assert (w.pupil_px, w.detector_px) == (calib.pupil.shape[0], calib.reference_frame.shape[0])
    rng = np.random.default_rng(4)
    opd = rng.normal(0, 80, calib.pupil.shape) * calib.pupil
    got = w.frame(opd)
    want = sim.frame(calib.path, opd, tmp_path, "--noiseless")
    assert np.array_equal(got.astype(np.float64), want)
    flat = w.frame(np.zeros_like(opd))
    assert np.array_equal(flat, calib.reference_frame)   # the flat frame is the calibration's I0
    for seed in (0, 11):
        adu = w.expose(got, 9.0, seed)
        want = sim.frame(calib.path, opd, tmp_path, "--magnitude", 9, "--seed", seed, name=f"n{seed}")
        assert np.array_equal(adu.astype(np.float64), want)
    ph = sim.frame(calib.path, opd, tmp_path, "--noiseless", "--magnitude", 9, name="ph")
    assert np.allclose(got.astype(np.float64) * w.photons(9.0), ph, rtol=1e-6)


@pytest.mark.parametrize("streams", ["frame", "pixel"])
def test_wfs_noise_statistics(calib, streams):
    """Mean ADU = photons x fraction x EM gain / (e-/ADU) over independent noise streams (index)."""
    w = Wfs(calib.path, so_path=SIM_SO)
    p = calib.meta["params"]
    frac = w.frame(np.zeros(calib.pupil.shape))
    n = 400
    acc = np.zeros(frac.shape)
    acc2 = np.zeros(frac.shape)
    for i in range(n):
        e = w.expose(frac, 8.0, 5, index=i, streams=streams).astype(np.float64)
        acc += e
        acc2 += e * e
    mean = acc / n
    expect = (w.photons(8.0) * frac + p["dark_e"]) * p["em_gain"] / p["e_per_adu"]
    bright = frac > 0.5 * frac.max()
    # EMCCD: variance per frame ~ 2 n g^2 (excess factor 2); the mean of n frames is within 4 sigma
    sig = np.sqrt(2 * (w.photons(8.0) * frac[bright]) / n) * p["em_gain"] / p["e_per_adu"]
    assert np.all(np.abs(mean[bright] - expect[bright]) < 4 * sig + 0.5)
    assert abs(mean[bright].sum() / expect[bright].sum() - 1) < 0.01
    # EMCCD excess noise: variance = 2 x mean electrons x gain^2 (in ADU^2), read noise aside
    var = acc2 / n - mean ** 2
    want_var = 2 * (w.photons(8.0) * frac[bright] + p["dark_e"]) * (p["em_gain"] / p["e_per_adu"]) ** 2
    assert abs(var[bright].sum() / want_var.sum() - 1) < 0.05
    # different indices are different streams, the same index the same
    assert not np.array_equal(w.expose(frac, 8.0, 5, 0, streams=streams), w.expose(frac, 8.0, 5, 1, streams=streams))
    assert np.array_equal(w.expose(frac, 8.0, 5, 3, streams=streams), w.expose(frac, 8.0, 5, 3, streams=streams))


def test_wfs_pixel_streams_are_local(calib):
    """With one stream per pixel a pixel's ADU depends on its own photon count only: raising one
    pixel's flux changes that pixel alone, in every frame (with one stream per frame, a rejection
    step that goes the other way shifts the draws of every pixel after it)."""
    w = Wfs(calib.path, so_path=SIM_SO)
    frac = w.frame(np.random.default_rng(2).normal(0, 60, calib.pupil.shape) * calib.pupil)
    lit = np.flatnonzero(frac > 0.2 * frac.max())
    j = np.unravel_index(lit[len(lit) // 3], frac.shape)   # lit, not saturated once doubled
    bumped = frac.copy()
    bumped[j] *= 2.0
    # a bright star: tens of photons per pixel, where the Poisson draw is by rejection
    n_bumped = 0
    for i in range(20):
        a, b = (w.expose(f, 4.0, 3, i, streams="pixel") for f in (frac, bumped))
        assert not np.any(np.delete(a != b, np.ravel_multi_index(j, a.shape)))
        n_bumped += int(a[j] != b[j])
    assert n_bumped >= 18          # the bumped pixel itself (doubled flux: a different count)
    # pixel streams are not the frame stream, and bad names are refused
    assert not np.array_equal(w.expose(frac, 9.0, 3, 7, streams="pixel"), w.expose(frac, 9.0, 3, 7))
    with pytest.raises(ValueError, match="streams must be one of"):
        w.expose(frac, 9.0, 3, 7, streams="row")
