"""Bad input: exit status 2, exactly one line on stderr, and nothing written (no output file or
directory, no temporary left beside it)."""
import numpy as np
import pytest


def check_rejected(r, out, parent):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert len(lines) == 1, r.stderr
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
