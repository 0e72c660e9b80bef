"""The released reconstructor (models/<name>/, the default model of `make`) on a test set simulated
now, with a seed no training or model selection used: its accuracy at 150 nm RMS, magnitude 8,
through the C library, against the numbers of its model card (card.json beside the manifest).

Needs the default build (`make`: the library generated from the released model and the default
calibration). Statistical tolerance: the card's ratio (hybrid / slopes linear, mean residual RSS over
the predicted modes, frames with RMS in 145-155 nm) must lie within 4 bootstrap standard errors of
the ratio measured on the fresh frames, plus 0.01 for the card's own sampling error."""
import json
import os
import subprocess

import numpy as np
import pytest

from conftest import ROOT, THREADS

MODEL = ROOT / os.environ.get("PWFS_RELEASED_MODEL", "models/hybrid_quadrant_shape")
CALIB = ROOT / "build" / "calib" / "default"
CLI = ROOT / "build" / "bin" / "pwfs-reconstruct"
FRESH_SEED = 9001          # not among mk/ship.mk's, mk/reproduce.mk's or the demo's seeds
N_FRAMES = 80

pytestmark = pytest.mark.skipif(not (MODEL / "manifest.json").is_file(), reason=f"no released model at {MODEL}")


@pytest.fixture(scope="module")
def fresh(sim, tmp_path_factory):
    from pwfs_evaluation.clib import c_build_info
    from pwfs_trainer.export import model_hash

    info = c_build_info(str(CLI))
    assert info["model_sha256"] == model_hash(str(MODEL)), \
        f"{CLI} is not built from {MODEL} (run make)"
    d = tmp_path_factory.mktemp("released") / "test"
    sim.run("dataset", "--calib", CALIB, "--out", d, "--frames", N_FRAMES, "--magnitude", 8, "--fvalue", 2.0,
            "--seed", FRESH_SEED, "--rms-min-nm", 145, "--rms-max-nm", 155, "--threads", THREADS)
    return d


def run_path(frames, path, out):
    r = subprocess.run([str(CLI), "--frames", str(frames), "--out", str(out), "--path", path, "--threads", "2"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return np.load(out).astype(np.float64)


def test_released_model_matches_its_card_at_150nm(fresh, tmp_path):
    from pwfs_evaluation.metrics import rss_residual

    card = json.loads((MODEL / "card.json").read_text())["c_library"]["m8_p2.0_145_155nm"]
    n = json.loads((MODEL / "manifest.json").read_text())["n_modes"]
    truth = np.load(fresh / "coeffs.npy")
    res = {p: rss_residual(run_path(fresh / "frames.npy", p, tmp_path / f"{p}.npy"), truth, n)
           for p in ("hybrid", "slopes")}
    ratio = res["hybrid"].mean() / res["slopes"].mean()
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(truth), size=(2000, len(truth)))
    boot = res["hybrid"][idx].mean(1) / res["slopes"][idx].mean(1)
    tol = 4 * boot.std() + 0.01
    print(f"fresh: hybrid {res['hybrid'].mean():.1f} nm, slopes {res['slopes'].mean():.1f} nm, ratio {ratio:.3f} "
          f"+/- {boot.std():.3f}; card {card['ratio_hybrid_slopes']:.3f}")
    assert abs(ratio - card["ratio_hybrid_slopes"]) <= tol
    # and the reconstructor it ships beats the linear one there (the card's claim, not just its number)
    assert ratio < 1
