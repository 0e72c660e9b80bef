"""Training data from the closed loop: `pwfs-loop --record-residuals` writes the residual maps the WFS
saw (their RMS is the run's per-step residual, the same bytes for a seed whatever ran beside the
recorded loop), and `pwfs_loop.residual_data` turns loop runs into a noiseless `pwfs-sim dataset --maps`
that the trainer reads beside an open-loop one. On conftest's reduced grid with test_loop_run's small
random model."""
import json
import os

import numpy as np
import pytest

from test_loop_run import LOOP, PY, ROOT, run, small  # noqa: F401  (small: the fixture)

STEPS, TRANSIENT = 40, 15


def loop(small, out, *extra, check=True):
    return run(*LOOP, "--out", out, "--config", small["cfg"], *extra, check=check)


def test_recorded_maps_are_the_residual_the_loop_reports(small, tmp_path):
    f = tmp_path / "maps" / "res.npy"
    loop(small, tmp_path / "a", "--reconstructors", "slopes", "--seed", 3, "--record-residuals", f,
         "--record-every", 4)
    maps = np.load(f)
    n = (STEPS - TRANSIENT) // 4
    P = small["calib"].pupil.shape[0]
    assert maps.shape == (n, P, P) and maps.dtype == np.float32
    pup = small["calib"].pupil.astype(bool)
    assert np.all(maps[:, ~pup] == 0)
    inside = maps[:, pup].astype(np.float64)
    assert np.all(np.abs(inside.mean(axis=1)) < 1e-4 * np.sqrt(np.mean(inside ** 2, axis=1)))
    steps = TRANSIENT + 4 * np.arange(n)
    res = np.load(tmp_path / "a" / "slopes_residual_nm.npy")
    np.testing.assert_allclose(np.sqrt(np.mean(inside ** 2, axis=1)), res[steps], rtol=1e-4)
    rec = json.loads((tmp_path / "a" / "summary.json").read_text())["record"]
    assert rec == {"path": str(f), "reconstructor": "slopes", "every": 4, "steps": steps.tolist(),
                   "n_maps": n, "n_planned": n}
    assert [p.name for p in f.parent.iterdir()] == ["res.npy"]           # no temporary left


def test_recording_is_deterministic_and_recorded_loop_independent(small, tmp_path):
    a, b = tmp_path / "a.npy", tmp_path / "b.npy"
    loop(small, tmp_path / "ra", "--reconstructors", "slopes_gc", "--seed", 5, "--record-residuals", a,
         "--record-every", 5)
    # slopes_gc recorded beside slopes, on two threads: the same maps
    loop(small, tmp_path / "rb", "--reconstructors", "slopes,slopes_gc", "--threads", 2, "--seed", 5,
         "--record-residuals", b, "--record-every", 5, "--record-reconstructor", "slopes_gc")
    assert a.read_bytes() == b.read_bytes()
    c = tmp_path / "c.npy"                                                # the default: the first run
    loop(small, tmp_path / "rc", "--reconstructors", "slopes,slopes_gc", "--seed", 5, "--record-residuals", c,
         "--record-every", 5)
    assert json.loads((tmp_path / "rc" / "summary.json").read_text())["record"]["reconstructor"] == "slopes"
    assert c.read_bytes() != a.read_bytes()


@pytest.mark.parametrize("what", ["not_run", "too_sparse", "suffix", "every_zero"])
def test_bad_recording_refused(small, tmp_path, what):
    f = tmp_path / "res.npy"
    extra = {"not_run": ["--reconstructors", "slopes", "--record-reconstructor", "hybrid"],
             "too_sparse": ["--record-every", STEPS],
             "suffix": [],
             "every_zero": ["--record-every", 0]}[what]
    target = tmp_path / "res.txt" if what == "suffix" else f
    out = tmp_path / "out"
    r = loop(small, out, "--record-residuals", target, *extra, check=False)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("pwfs-loop: "), r.stderr
    assert {"not_run": "hybrid", "too_sparse": "records no map", "suffix": ".npy",
            "every_zero": "record_every"}[what] in lines[0]
    assert not out.exists() and not list(tmp_path.iterdir())


SIM = os.path.join(ROOT, "build", "bin", "pwfs-sim")


def loop_data(small, out, *extra, check=True):
    return run(PY, "-m", "pwfs_loop.residual_data", "--out", out, "--loop-config", small["cfg"],
               "--sim-so", os.path.join(ROOT, "build", "lib", "libpwfsloop_sim.so"), "--seeing", "0.8,1.2",
               "--magnitudes", 8, "--gains", 0.4, "--steps", STEPS, "--transient-steps", TRANSIENT,
               "--every", 5, "--seeds", 1000, "--probe-steps", 4, *extra, check=check)


@pytest.fixture(scope="module")
def loop_set(small, tmp_path_factory):
    out = tmp_path_factory.mktemp("loopdata") / "ds"
    r = loop_data(small, out)
    return out, r.stderr


def test_loop_data_is_a_maps_dataset_of_the_runs(small, loop_set):
    out, log = loop_set
    assert "ms per loop step" in log and "expected at most" in log
    meta = json.loads((out / "metadata.json").read_text())
    idx = json.loads((out / "loop_runs.json").read_text())
    n_run = (STEPS - TRANSIENT) // 5
    assert [r["run"] for r in idx["runs"]] == ["seed1000_seeing0.8_mag8_g0.4", "seed1000_seeing1.2_mag8_g0.4"]
    assert all(r["reconstructor"] == "slopes_gc" and r["used"] for r in idx["runs"])   # the model has it
    maps = np.load(out / "residual_maps_nm.npy")
    runs = [np.load(out / "runs" / f"{r['run']}.npy") for r in idx["runs"]]
    assert maps.tobytes() == np.concatenate(runs).tobytes() and maps.shape[0] == 2 * n_run
    assert meta["source"]["kind"] == "maps" and meta["source"]["path"] == str(out / "residual_maps_nm.npy")
    assert meta["noiseless"] is True and meta["n_frames"] == 2 * n_run
    assert np.load(out / "frames_noiseless.npy").shape[0] == 2 * n_run
    np.testing.assert_allclose(np.load(out / "rms_nm.npy"),
                               [r for run_ in idx["runs"] for r in
                                np.load(out / "runs" / run_["run"] / "slopes_gc_residual_nm.npy")[run_["steps"]]],
                               rtol=1e-4)
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    # resumable: a second run runs nothing and rewrites nothing
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and p.name != "loop_data.json"}
    r = loop_data(small, out)
    assert "0 to run" in r.stderr and "is complete" in r.stderr
    assert {p: p.stat().st_mtime_ns for p in before} == before


def test_loop_data_dry_run_and_refusals(small, tmp_path):
    out = tmp_path / "dry"
    r = loop_data(small, out, "--dry-run")
    assert "expected at most" in r.stderr and not out.exists()
    for extra, what in ((["--seeds", 1], "1000 and up"), (["--every", STEPS], "records no map"),
                        (["--reconstructor", "frame_x"], "frame_x")):
        r = loop_data(small, out, *extra, check=False)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and what in lines[0], r.stderr
        assert not out.exists()


def test_trainer_reads_loop_data_beside_open_loop_data(small, loop_set, tmp_path):
    """One epoch on the loop set and a drawn open-loop set together, fresh noise over a magnitude
    range from their noiseless frames; validation on a noisy drawn set (12 s here under load: not
    slow)."""
    out, _ = loop_set
    cal = str(small["calib"].path)
    run(SIM, "dataset", "--calib", cal, "--out", tmp_path / "ol", "--frames", 16, "--noiseless", "--seed", 21)
    run(SIM, "dataset", "--calib", cal, "--out", tmp_path / "val", "--frames", 8, "--magnitude", 9, "--seed", 22)
    r = run(PY, "-m", "pwfs_trainer.train", "--config", "demo", "--train", out, tmp_path / "ol",
            "--val", tmp_path / "val", "--calib", cal, "--out", tmp_path / "run", "--no-progress",
            "--max-epochs=1", "--channels=4", "--depth=1", "--n-modes=8", "--batch-size=8",
            "--fresh-noise=true", "--mag-min=8", "--mag-max=10", "--threads=2", "--bf16=false",
            "--channels-last=false")
    log = json.loads((tmp_path / "run" / "log.json").read_text())
    sets = log["provenance"]["train"]["sets"]
    assert [d["dir"] for d in sets] == [str(out), str(tmp_path / "ol")], r.stderr[-2000:]
    assert [d["n_frames"] for d in sets] == [2 * ((STEPS - TRANSIENT) // 5), 16]
    assert all(d["frames"] == "noiseless" for d in sets)
    assert log["state"]["status"] == "done" and log["state"]["curves"][0]["steps"] > 0
    assert np.isfinite(log["state"]["curves"][0]["val_rss_nm"])
