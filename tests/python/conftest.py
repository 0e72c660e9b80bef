"""Shared fixtures of the simulator integration tests (tests/python/test_sim_*.py).

- `sim`: runs build/bin/pwfs-sim (fails clearly when it has not been built: `make build/bin/pwfs-sim`).
- `calib`: one small calibration, built once per session in a temporary directory, on a REDUCED grid
  (48 px pupil, 16 detector px across each pupil image, 40 x 40 detector, 120 px FFT, 100 KL modes
  from a 16 x 16 DM) so it takes seconds; the physics tests run on it.
- `calib_frac`: a second, tiny calibration whose geometry is deliberately non-integer (2.75 simulation
  px per detector px, a 27.5 px pyramid shift, a detector window not aligned to the FFT grid), so the
  NumPy cross-check exercises the sub-pixel mask shift and the fractional flux-conserving rebinning;
  it has no field stop (field_stop_ld = 0), the others have one.
- `calib_default`: the paper's optical geometry with only 10 KL modes (seconds), for the cross-check
  and the valid-pixel count at the real grid.
- Datasets shared by several tests are session fixtures too (`dataset_p20`, ...).

Tests marked `slow` are skipped unless pytest runs with `--run-slow` (or PWFS_RUN_SLOW=1), so
`make test` stays within its budget.
"""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
SIM = Path(os.environ.get("PWFS_SIM", ROOT / "build" / "bin" / "pwfs-sim"))

import pwfs_numpy_optics as npo

# The reduced geometry (see pwfs_params_validate: even pupil_det_px and detector_px, the detector
# spans detector_px * pupil_px / pupil_det_px = 120 <= fft_px simulation px, fft_px >= 2 pupil_px,
# the field stop fits the focal field: field_stop_ld/2 at the shortest wavelength <= pupil_px/2).
# The field stop keeps the paper's proportion to the pupil sampling: 103.4 / 176 * 48 = 28.
SMALL = {
    "pupil_px": 48,
    "fft_px": 120,
    "detector_px": 40,
    "pupil_det_px": 16,
    "pupil_offset_det_px": 10,
    "field_stop_ld": 28.0,
    "n_modes": 100,
    "dm_act_across": 16,
}
# Non-integer geometry: q = 44/16 = 2.75, s = 27.5, X0 = 56 - 55 = 1, 112 >= 110 spanned; no stop.
FRAC = {
    "pupil_px": 44,
    "fft_px": 112,
    "detector_px": 40,
    "pupil_det_px": 16,
    "pupil_offset_det_px": 10,
    "field_stop_ld": 0.0,  # no field stop: the other branch of the contract
    "n_modes": 20,
    "dm_act_across": 10,
}
# The paper's optics and detector geometry (176 px pupil, 432 px FFT, 140 x 140 detector, 60 px
# pupil images) with only 10 KL modes from an 8 x 8 DM, so it calibrates in a few seconds.
DEFAULT_OPTICS = {"n_modes": 10, "dm_act_across": 8}
THREADS = "2"
TIMEOUT = 600


def flags(d: dict) -> list[str]:
    out = []
    for k, v in d.items():
        out += ["--" + k.replace("_", "-"), str(v)]
    return out


def pytest_addoption(parser):
    parser.addoption("--run-slow", action="store_true", default=False,
                     help="also run tests marked slow")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long-running simulator test (skipped by make test)")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--run-slow") or os.environ.get("PWFS_RUN_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow: run with --run-slow or PWFS_RUN_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


class Sim:
    """Runs pwfs-sim. `run(...)` raises with stderr on a non-zero exit; `raw(...)` does not."""

    def __init__(self, exe: Path):
        self.exe = exe

    def raw(self, *args, timeout=TIMEOUT, env=None):
        return subprocess.run([str(self.exe), *map(str, args)], capture_output=True, text=True,
                              timeout=timeout, env=env)

    def run(self, *args, timeout=TIMEOUT):
        r = self.raw(*args, timeout=timeout)
        if r.returncode != 0:
            raise AssertionError(f"pwfs-sim {' '.join(map(str, args))} exited {r.returncode}:\n"
                                 f"{r.stderr.strip()[-3000:]}")
        return r

    def frame(self, calib: Path, opd: np.ndarray, out_dir: Path, *extra, name="opd"):
        """One frame from an OPD map (written as float64 .npy), returned as float64."""
        phase = out_dir / f"{name}.npy"
        out = out_dir / f"{name}_frame.npy"
        np.save(phase, np.asarray(opd, np.float64))
        self.run("frame", "--calib", calib, "--phase", phase, "--out", out, *extra)
        return np.load(out).astype(np.float64)


@pytest.fixture(scope="session")
def sim() -> Sim:
    if not (SIM.is_file() and os.access(SIM, os.X_OK)):
        pytest.fail(f"{SIM} is missing: build it with `make build/bin/pwfs-sim`")
    return Sim(SIM)


class Calib:
    """A calibration directory with lazily loaded arrays and its parameters."""

    def __init__(self, path: Path):
        self.path = path
        self._cache = {}
        self.params = npo.params_from_metadata(path / "metadata.json")
        self.meta = json.loads((path / "metadata.json").read_text())

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        if name not in self._cache:
            f = self.path / f"{name}.npy"
            if not f.exists():
                raise AttributeError(f"{f} does not exist")
            self._cache[name] = np.load(f)
        return self._cache[name]


def _calibrate(sim: Sim, tmp_path_factory, name: str, geometry: dict) -> Calib:
    d = tmp_path_factory.mktemp(name) / "calib"
    sim.run("calibrate", "--out", d, "--threads", THREADS, *flags(geometry))
    return Calib(d)


@pytest.fixture(scope="session")
def calib(sim, tmp_path_factory) -> Calib:
    return _calibrate(sim, tmp_path_factory, "small", SMALL)


@pytest.fixture(scope="session")
def calib_frac(sim, tmp_path_factory) -> Calib:
    return _calibrate(sim, tmp_path_factory, "frac", FRAC)


@pytest.fixture(scope="session")
def calib_default(sim, tmp_path_factory) -> Calib:
    return _calibrate(sim, tmp_path_factory, "default", DEFAULT_OPTICS)


class Dataset:
    def __init__(self, path: Path):
        self.path = path
        self._cache = {}
        self.meta = json.loads((path / "metadata.json").read_text())

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        if name not in self._cache:
            f = self.path / f"{name}.npy"
            if not f.exists():
                raise AttributeError(f"{f} does not exist")
            self._cache[name] = np.load(f)
        return self._cache[name]


def make_dataset(sim: Sim, calib: Calib, out: Path, *args) -> Dataset:
    sim.run("dataset", "--calib", calib.path, "--out", out, "--threads", THREADS, *args)
    return Dataset(out)


# A noiseless dataset over the full RMS range (p = 2.0), with its maps (--save-maps: maps_nm.npy),
# shared by the reconstructor, flux and cross-check tests.
N_NOISELESS = 240


@pytest.fixture(scope="session")
def dataset_noiseless(sim, calib, tmp_path_factory) -> Dataset:
    out = tmp_path_factory.mktemp("noiseless") / "ds"
    return make_dataset(sim, calib, out, "--frames", N_NOISELESS, "--noiseless", "--fvalue", 2.0,
                        "--seed", 7, "--save-maps")
