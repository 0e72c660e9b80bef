"""Frame i depends only on (seed, i): any thread count and any shard split give byte-identical files;
`noise` with the dataset's seed and magnitude reproduces its frames.npy."""
import filecmp

import numpy as np
import pytest

from conftest import Dataset

N = 12
ARGS = ["--frames", N, "--magnitude", 9, "--seed", 11, "--save-noiseless"]


def npy_files(d):
    return sorted(f.name for f in d.iterdir() if f.suffix == ".npy")


def assert_same_npy(a, b):
    fa, fb = npy_files(a), npy_files(b)
    assert fa == fb and "frames.npy" in fa and "coeffs.npy" in fa
    differ = [f for f in fa if not filecmp.cmp(a / f, b / f, shallow=False)]
    assert not differ, f"{a} and {b} differ in {differ}"


@pytest.fixture(scope="module")
def runs(sim, calib, tmp_path_factory):
    base = tmp_path_factory.mktemp("det")
    out = {}
    for t in (1, 2):
        d = base / f"t{t}"
        sim.run("dataset", "--calib", calib.path, "--out", d, "--threads", t, *ARGS)
        out[f"t{t}"] = d
    for n in (2, 3):
        shards = []
        for i in range(n):
            d = base / f"s{n}_{i}"
            sim.run("dataset", "--calib", calib.path, "--out", d, "--threads", 2,
                    "--shard", f"{i}/{n}", *ARGS)
            shards.append(d)
        m = base / f"merged{n}"
        sim.run("merge", "--out", m, *shards)
        out[f"shards{n}"] = shards
        out[f"merged{n}"] = m
    return out


def test_threads_1_vs_2_identical(runs):
    assert_same_npy(runs["t1"], runs["t2"])


@pytest.mark.parametrize("n", [2, 3])
def test_shard_splits_merge_to_identical_files(runs, n):
    assert_same_npy(runs["t2"], runs[f"merged{n}"])


def test_shards_are_contiguous_chunks(runs):
    full = np.load(runs["t2"] / "coeffs.npy")
    parts = [np.load(d / "coeffs.npy") for d in runs["shards3"]]
    assert sum(len(p) for p in parts) == N
    assert all(len(p) > 0 for p in parts)
    assert np.array_equal(np.concatenate(parts), full)


def test_dataset_is_not_constant(runs):
    """Guards the tests above against trivially identical output."""
    ds = Dataset(runs["t2"])
    assert len(np.unique(ds.rms_nm)) == N
    assert not np.array_equal(ds.frames[0], ds.frames[1])


def test_noise_reproduces_frames(sim, runs, tmp_path):
    src = runs["t2"]
    sim.run("noise", "--from", src, "--out", tmp_path / "same", "--magnitude", 9, "--seed", 11,
            "--threads", 2)
    assert filecmp.cmp(src / "frames.npy", tmp_path / "same" / "frames.npy", shallow=False)
    # another seed or another magnitude gives other frames
    sim.run("noise", "--from", src, "--out", tmp_path / "seed12", "--magnitude", 9, "--seed", 12)
    assert not filecmp.cmp(src / "frames.npy", tmp_path / "seed12" / "frames.npy", shallow=False)
    sim.run("noise", "--from", src, "--out", tmp_path / "mag10", "--magnitude", 10, "--seed", 11)
    f9 = np.load(src / "frames.npy").astype(np.float64)
    f10 = np.load(tmp_path / "mag10" / "frames.npy").astype(np.float64)
    assert f10.sum() < 0.5 * f9.sum()  # 10^-0.4 = 0.40 of the photons


def test_calibration_reused_when_unchanged(sim, calib):
    before = {f.name: f.read_bytes() for f in calib.path.iterdir() if f.suffix == ".npy"}
    from conftest import SMALL, THREADS, flags
    sim.run("calibrate", "--out", calib.path, "--threads", THREADS, *flags(SMALL))
    after = {f.name: f.read_bytes() for f in calib.path.iterdir() if f.suffix == ".npy"}
    assert before == after
