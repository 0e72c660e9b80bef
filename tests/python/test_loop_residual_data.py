"""Training data from the closed loop: `pwfs-loop --record-residuals` writes the residual maps the WFS
saw (their RMS is the run's per-step residual, the same bytes for a seed whatever ran beside the
recorded loop), and `loop.residual_data` turns loop runs into a noiseless `pwfs-sim dataset --maps`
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
