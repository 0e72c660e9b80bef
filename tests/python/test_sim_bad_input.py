"""Bad input: exit status 2, exactly one line on stderr, and nothing written (no output file or
directory, no temporary left beside it). Covers the options, the geometry, the phase map (shape,
dtype, non-finite values), missing or truncated calibration arrays, `merge` of shards that are not
one dataset, and counts of zero (--frames, --threads)."""
import numpy as np
import pytest


def check_rejected(r, out, parent):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("pwfs-sim"), lines[0]  # says who is complaining
    assert not out.exists(), f"{out} was created"
    leftovers = [f.name for f in parent.iterdir() if f.name.startswith(out.name)]
    assert not leftovers, leftovers
    return lines[0]


def test_unknown_flag(sim, tmp_path):
    out = tmp_path / "cal"
    r = sim.raw("calibrate", "--out", out, "--no-such-flag", "1")
    msg = check_rejected(r, out, tmp_path)
    assert "no-such-flag" in msg or "no_such_flag" in msg


def test_unknown_command(sim, tmp_path):
    r = sim.raw("frobnicate", "--out", tmp_path / "x")
    check_rejected(r, tmp_path / "x", tmp_path)


@pytest.mark.parametrize("flag,value", [("--pupil-px", "3"), ("--fvalue", "99"),
                                        ("--valid_threshold", "0"), ("--n-lambda", "2.5"),
                                        ("--detector-px", "abc")])
def test_out_of_range_or_malformed_value(sim, tmp_path, flag, value):
    out = tmp_path / "cal"
    r = sim.raw("calibrate", "--out", out, flag, value)
    check_rejected(r, out, tmp_path)


@pytest.mark.parametrize("args", [
    ["--detector-px", "41"],  # must be even
    ["--fft-px", "300"],  # < 2 pupil_px
    # the default 103.4 lambda0/D field stop does not fit a 48 px pupil's focal field
    ["--pupil-px", "48", "--fft-px", "120", "--detector-px", "40", "--pupil-det-px", "16",
     "--pupil-offset-det-px", "10"],
])
def test_inconsistent_geometry(sim, tmp_path, args):
    out = tmp_path / "cal"
    r = sim.raw("calibrate", "--out", out, *args)
    check_rejected(r, out, tmp_path)


def test_dataset_out_of_range(sim, calib, tmp_path):
    out = tmp_path / "ds"
    r = sim.raw("dataset", "--calib", calib.path, "--out", out, "--frames", 2, "--magnitude", 8,
                "--seed", 1, "--fvalue", "99")
    check_rejected(r, out, tmp_path)
    r = sim.raw("dataset", "--calib", calib.path, "--out", out, "--frames", 2, "--magnitude", 8,
                "--seed", 1, "--shard", "3/3")
    check_rejected(r, out, tmp_path)


def test_dataset_missing_required(sim, calib, tmp_path):
    out = tmp_path / "ds"
    r = sim.raw("dataset", "--calib", calib.path, "--out", out, "--magnitude", 8, "--seed", 1)
    check_rejected(r, out, tmp_path)


@pytest.mark.parametrize("shape", [(10, 10), (48, 48, 1), (47, 48)])
def test_wrong_shape_phase(sim, calib, tmp_path, shape):
    phase = tmp_path / "phase.npy"
    np.save(phase, np.zeros(shape))
    out = tmp_path / "frame.npy"
    r = sim.raw("frame", "--calib", calib.path, "--phase", phase, "--out", out, "--noiseless")
    check_rejected(r, out, tmp_path)


def test_unreadable_phase(sim, calib, tmp_path):
    phase = tmp_path / "phase.npy"
    phase.write_bytes(b"not an npy file at all")
    out = tmp_path / "frame.npy"
    r = sim.raw("frame", "--calib", calib.path, "--phase", phase, "--out", out, "--noiseless")
    check_rejected(r, out, tmp_path)
    np.save(phase, np.zeros((48, 48), np.int32))  # wrong dtype
    r = sim.raw("frame", "--calib", calib.path, "--phase", phase, "--out", out, "--noiseless")
    check_rejected(r, out, tmp_path)
    r = sim.raw("frame", "--calib", calib.path, "--phase", tmp_path / "missing.npy", "--out", out,
                "--noiseless")
    check_rejected(r, out, tmp_path)


def test_missing_calibration(sim, tmp_path):
    phase = tmp_path / "phase.npy"
    np.save(phase, np.zeros((48, 48)))
    out = tmp_path / "frame.npy"
    r = sim.raw("frame", "--calib", tmp_path / "nope", "--phase", phase, "--out", out, "--noiseless")
    check_rejected(r, out, tmp_path)
    ds = tmp_path / "ds"
    r = sim.raw("dataset", "--calib", tmp_path / "nope", "--out", ds, "--frames", 2, "--magnitude",
                8, "--seed", 1)
    check_rejected(r, ds, tmp_path)


def test_noise_from_missing_dataset(sim, tmp_path):
    out = tmp_path / "n"
    r = sim.raw("noise", "--from", tmp_path / "nope", "--out", out, "--magnitude", 8, "--seed", 1)
    check_rejected(r, out, tmp_path)


# ---- merge: shards that do not make one dataset ------------------------------------------------
def _shard(sim, calib, out, shard, seed=1):
    sim.run("dataset", "--calib", calib.path, "--out", out, "--frames", 4, "--magnitude", 8,
            "--seed", seed, "--shard", shard, "--threads", 1)
    return out


@pytest.fixture(scope="module")
def shards(sim, calib, tmp_path_factory):
    d = tmp_path_factory.mktemp("shards")
    return {"a0": _shard(sim, calib, d / "a0", "0/2"), "a1": _shard(sim, calib, d / "a1", "1/2"),
            "b1": _shard(sim, calib, d / "b1", "1/2", seed=2), "c0": _shard(sim, calib, d / "c0", "0/3")}


@pytest.mark.parametrize("names", [["a0"], ["a1"], ["a0", "a0"], ["a0", "b1"], ["a0", "c0"]],
                         ids=["missing-last", "missing-first", "twice", "other-seed", "other-count"])
def test_merge_rejects_shards_that_are_not_one_dataset(sim, shards, tmp_path, names):
    out = tmp_path / "ds"
    r = sim.raw("merge", "--out", out, *[shards[n] for n in names])
    check_rejected(r, out, tmp_path)


def test_merge_rejects_a_missing_shard_directory(sim, shards, tmp_path):
    out = tmp_path / "ds"
    r = sim.raw("merge", "--out", out, shards["a0"], tmp_path / "nope")
    msg = check_rejected(r, out, tmp_path)
    assert "nope" in msg
    r = sim.raw("merge", "--out", out)
    check_rejected(r, out, tmp_path)


def test_merge_of_good_shards_still_works(sim, shards, tmp_path):
    out = tmp_path / "ds"
    r = sim.raw("merge", "--out", out, shards["a0"], shards["a1"])
    assert r.returncode == 0, r.stderr
    assert np.load(out / "frames.npy").shape[0] == 4


# ---- a corrupted calibration: a truncated .npy -------------------------------------------------
# `frame` reads only what one frame needs (not the KL modes); `dataset` reads the modes too.
@pytest.mark.parametrize("name,commands", [("kl_modes.npy", ["dataset"]),
                                           ("reference_frame.npy", ["frame", "dataset"]),
                                           ("pupil.npy", ["frame", "dataset"])])
def test_truncated_calibration_array(sim, calib, tmp_path, name, commands):
    bad = tmp_path / "calib"
    bad.mkdir()
    for f in calib.path.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    data = (bad / name).read_bytes()
    (bad / name).write_bytes(data[: len(data) // 2])
    phase = tmp_path / "phase.npy"
    np.save(phase, np.zeros((48, 48)))
    if "frame" in commands:
        out = tmp_path / "frame.npy"
        r = sim.raw("frame", "--calib", bad, "--phase", phase, "--out", out, "--noiseless")
        assert name in check_rejected(r, out, tmp_path)
    ds = tmp_path / "ds"
    r = sim.raw("dataset", "--calib", bad, "--out", ds, "--frames", 2, "--magnitude", 8, "--seed", 1)
    assert name in check_rejected(r, ds, tmp_path)


# ---- values that make no frame -----------------------------------------------------------------
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_opd(sim, calib, tmp_path, value):
    opd = np.zeros((48, 48))
    opd[20, 21] = value
    phase = tmp_path / "phase.npy"
    np.save(phase, opd)
    out = tmp_path / "frame.npy"
    r = sim.raw("frame", "--calib", calib.path, "--phase", phase, "--out", out, "--noiseless")
    check_rejected(r, out, tmp_path)


def test_zero_frames(sim, calib, tmp_path):
    out = tmp_path / "ds"
    r = sim.raw("dataset", "--calib", calib.path, "--out", out, "--frames", 0, "--magnitude", 8,
                "--seed", 1)
    check_rejected(r, out, tmp_path)


@pytest.mark.parametrize("command", ["calibrate", "dataset", "noise"])
def test_zero_threads(sim, calib, shards, tmp_path, command):
    out = tmp_path / "o"
    args = {"calibrate": ["calibrate", "--out", out],
            "dataset": ["dataset", "--calib", calib.path, "--out", out, "--frames", 2, "--magnitude",
                        8, "--seed", 1],
            "noise": ["noise", "--from", shards["a0"], "--out", out, "--magnitude", 9, "--seed", 1]}
    r = sim.raw(*args[command], "--threads", 0)
    check_rejected(r, out, tmp_path)
