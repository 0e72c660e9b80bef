"""`pwfs-sim dataset --maps`: frames from given OPD maps instead of drawn ones. A given map gives the
frame `pwfs-sim frame --phase` gives for it, bit for bit, and the projection NumPy computes from
kl_modes.npy; drawn maps saved with --save-maps and fed back give the same dataset to float32 rounding
of the maps (exactly, once the maps are float32); thread count and shard split change no byte; bad
maps and options meaningless for given maps are refused with one line, nothing written."""
import filecmp
import hashlib
import json

import numpy as np
import pytest

from conftest import THREADS, Dataset, make_dataset
from test_sim_bad_input import check_rejected

N = 6


def random_maps(calib, n, seed, dtype=np.float32):
    """Smooth maps: random low-order KL mixtures, a piston, garbage outside the pupil."""
    rng = np.random.default_rng(seed)
    kl = calib.kl_modes.astype(np.float64)
    pup = calib.pupil.astype(bool)
    amp = 60.0 / (1 + np.arange(kl.shape[0])) ** 0.8
    maps = np.einsum("nm,mij->nij", rng.standard_normal((n, kl.shape[0])) * amp, kl)
    maps += rng.uniform(-50, 50, (n, 1, 1))               # piston: the optics must not care
    maps[:, ~pup] = rng.uniform(-1e12, 1e12, (n, int((~pup).sum())))   # outside: ignored
    return maps.astype(dtype)


def save(path, arr):
    np.save(path, arr)
    return path


def dataset_from_maps(sim, calib, out, maps_file, *args):
    sim.run("dataset", "--calib", calib.path, "--out", out, "--maps", maps_file, "--threads", THREADS,
            *args)
    return Dataset(out)


@pytest.fixture(scope="module")
def given(calib, tmp_path_factory):
    d = tmp_path_factory.mktemp("maps")
    return {"dir": d, "f32": save(d / "maps32.npy", random_maps(calib, N, 1)),
            "f64": save(d / "maps64.npy", random_maps(calib, N, 2, np.float64))}


@pytest.mark.parametrize("dtype", ["f32", "f64"])
def test_frames_are_pwfs_sim_frame_and_coeffs_the_numpy_projection(sim, calib, given, tmp_path, dtype):
    f = given[dtype]
    ds = dataset_from_maps(sim, calib, tmp_path / "ds", f, "--noiseless", "--seed", 3)
    maps = np.load(f).astype(np.float64)
    pup = calib.pupil.astype(bool)
    assert ds.frames_noiseless.shape[0] == N and not (tmp_path / "ds" / "frames.npy").exists()
    for i in range(N):
        m = np.where(pup, maps[i], 0.0)                    # `frame` refuses the garbage outside
        ref = sim.frame(calib.path, m, tmp_path, "--noiseless", name=f"m{i}").astype(np.float32)
        assert ds.frames_noiseless[i].tobytes() == ref.tobytes(), i
    kl = calib.kl_modes.reshape(calib.kl_modes.shape[0], -1)[:, pup.ravel()].astype(np.float64)
    inside = maps.reshape(N, -1)[:, pup.ravel()]
    coef = inside @ kl.T / pup.sum()
    for i in range(N):
        assert np.max(np.abs(ds.coeffs[i] - coef[i])) <= 1e-5 * np.max(np.abs(coef[i])), i
    piston_free = inside - inside.mean(axis=1, keepdims=True)
    np.testing.assert_allclose(ds.rms_nm, np.sqrt(np.mean(piston_free ** 2, axis=1)), rtol=1e-6)
    np.testing.assert_allclose(ds.rss_nm, np.linalg.norm(ds.coeffs.astype(np.float64), axis=1), rtol=1e-6)
    assert ds.linear_slopes.shape == ds.coeffs.shape and ds.pupil_flux_fraction.shape == (N,)
    src = ds.meta["source"]
    assert src == {"kind": "maps", "path": str(f), "sha256": hashlib.sha256(f.read_bytes()).hexdigest(),
                   "shape": [N, 48, 48], "dtype": {"f32": "float32", "f64": "float64"}[dtype]}
    assert ds.meta["n_frames_total"] == N and ds.meta["noiseless"] is True


def test_drawn_maps_fed_back(sim, calib, tmp_path):
    """Drawn maps are double; --save-maps keeps them as float32, so fed back they agree to that
    rounding. A --maps dataset's own --save-maps holds exactly the maps it used: fed back, same bytes."""
    drawn = make_dataset(sim, calib, tmp_path / "drawn", "--frames", N, "--magnitude", 9, "--seed", 5,
                         "--save-maps", "--save-noiseless", "--fvalue", 2.5)
    assert drawn.meta["source"] == {"kind": "phase_screen"}
    back = dataset_from_maps(sim, calib, tmp_path / "back", tmp_path / "drawn" / "maps_nm.npy",
                             "--magnitude", 9, "--seed", 5, "--save-maps", "--save-noiseless")
    np.testing.assert_allclose(back.frames_noiseless, drawn.frames_noiseless, rtol=1e-4, atol=1e-9)
    for i in range(N):
        assert np.max(np.abs(back.coeffs[i] - drawn.coeffs[i])) <= 1e-5 * np.max(np.abs(drawn.coeffs[i]))
    np.testing.assert_allclose(back.rms_nm, drawn.rms_nm, rtol=1e-5)
    assert back.maps_nm.tobytes() == drawn.maps_nm.tobytes()
    again = dataset_from_maps(sim, calib, tmp_path / "again", tmp_path / "back" / "maps_nm.npy",
                              "--magnitude", 9, "--seed", 5, "--save-maps", "--save-noiseless")
    for f in ("frames.npy", "frames_noiseless.npy", "coeffs.npy", "rms_nm.npy", "rss_nm.npy",
              "linear_slopes.npy", "pupil_flux_fraction.npy", "maps_nm.npy"):
        assert filecmp.cmp(tmp_path / "back" / f, tmp_path / "again" / f, shallow=False), f


def test_thread_count_and_shards_change_no_byte(sim, calib, given, tmp_path):
    args = ["--calib", calib.path, "--maps", given["f32"], "--magnitude", 9, "--seed", 11, "--save-noiseless"]
    sim.run("dataset", "--out", tmp_path / "t1", "--threads", 1, *args)
    sim.run("dataset", "--out", tmp_path / "t2", "--threads", 2, *args)
    shards = [tmp_path / f"s{i}" for i in range(4)]
    for i, d in enumerate(shards):
        sim.run("dataset", "--out", d, "--threads", 2, "--shard", f"{i}/4", *args)
    sim.run("merge", "--out", tmp_path / "merged", *shards)
    names = sorted(p.name for p in (tmp_path / "t1").iterdir() if p.suffix == ".npy")
    assert "frames.npy" in names and "frames_noiseless.npy" in names
    for other in ("t2", "merged"):
        differ = [f for f in names if not filecmp.cmp(tmp_path / "t1" / f, tmp_path / other / f, shallow=False)]
        assert not differ, (other, differ)
    meta = [json.loads((tmp_path / d / "metadata.json").read_text()) for d in ("t1", "merged")]
    assert meta[0]["source"] == meta[1]["source"] and meta[1]["source"]["kind"] == "maps"
    # `noise` re-exposes the frames of the maps and keeps their source
    sim.run("noise", "--from", tmp_path / "t1", "--out", tmp_path / "n", "--magnitude", 9, "--seed", 11)
    assert filecmp.cmp(tmp_path / "t1" / "frames.npy", tmp_path / "n" / "frames.npy", shallow=False)
    assert json.loads((tmp_path / "n" / "metadata.json").read_text())["source"] == meta[0]["source"]


def test_frames_takes_the_first_maps(sim, calib, given, tmp_path):
    full = dataset_from_maps(sim, calib, tmp_path / "all", given["f32"], "--noiseless", "--seed", 1)
    part = dataset_from_maps(sim, calib, tmp_path / "part", given["f32"], "--noiseless", "--seed", 1,
                             "--frames", 4)
    assert part.meta["n_frames_total"] == 4 and part.meta["source"]["shape"][0] == N
    assert part.coeffs.tobytes() == full.coeffs[:4].tobytes()
    assert part.frames_noiseless.tobytes() == full.frames_noiseless[:4].tobytes()


@pytest.mark.parametrize("what", ["ndim", "shape", "dtype", "nan", "absurd", "few", "fvalue", "rms",
                                  "missing"])
def test_bad_maps_refused(sim, calib, tmp_path, what):
    P = 48
    pup = calib.pupil.astype(bool)
    maps = np.zeros((3, P, P), np.float32)
    extra = []
    if what == "ndim":
        maps = maps[0]
    elif what == "shape":
        maps = np.zeros((3, P + 2, P + 2), np.float32)
    elif what == "dtype":
        maps = maps.astype(np.int32)
    elif what == "nan":
        maps[1][pup] = np.nan
    elif what == "absurd":
        maps[2][np.argwhere(pup)[0][0], np.argwhere(pup)[0][1]] = 2e9
    elif what == "few":
        extra = ["--frames", 4]
    elif what == "fvalue":
        extra = ["--fvalue", 2.0]
    elif what == "rms":
        extra = ["--rms-min-nm", 10]
    src = tmp_path / "in" / "maps.npy"
    src.parent.mkdir()
    if what != "missing":
        np.save(src, maps)
    out = tmp_path / "ds"
    r = sim.raw("dataset", "--calib", calib.path, "--out", out, "--maps", src, "--noiseless", "--seed", 1, *extra)
    msg = check_rejected(r, out, tmp_path)
    assert {"ndim": "shape", "shape": "shape", "dtype": "float32 or float64", "nan": "map 1",
            "absurd": "map 2", "few": "only 3 maps", "fvalue": "--fvalue", "rms": "--rms-min-nm",
            "missing": "cannot read"}[what] in msg, msg


def test_nan_outside_the_pupil_is_ignored(sim, calib, given, tmp_path):
    maps = np.load(given["f32"])
    ref = dataset_from_maps(sim, calib, tmp_path / "ref", given["f32"], "--noiseless", "--seed", 1)
    maps[:, ~calib.pupil.astype(bool)] = np.nan
    ds = dataset_from_maps(sim, calib, tmp_path / "nan", save(tmp_path / "nan.npy", maps), "--noiseless",
                           "--seed", 1)
    assert ds.frames_noiseless.tobytes() == ref.frames_noiseless.tobytes()
    assert ds.coeffs.tobytes() == ref.coeffs.tobytes()


def test_odd_path_is_valid_json_and_noise_keeps_it(sim, calib, given, tmp_path):
    d = tmp_path / 'q"uote}brace\\back'
    d.mkdir()
    f = save(d / "m.npy", np.load(given["f32"])[:2])
    ds = dataset_from_maps(sim, calib, tmp_path / "ds", f, "--magnitude", 9, "--seed", 2, "--save-noiseless")
    assert ds.meta["source"]["path"] == str(f)
    sim.run("noise", "--from", tmp_path / "ds", "--out", tmp_path / "n", "--magnitude", 10, "--seed", 3)
    assert json.loads((tmp_path / "n" / "metadata.json").read_text())["source"] == ds.meta["source"]
