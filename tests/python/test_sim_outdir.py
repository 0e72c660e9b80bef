"""Output directories of killed runs: a later run removes the temporaries whose process is gone and
leaves those of live processes alone."""
import os


def test_stale_temporaries_of_dead_runs_are_removed(sim, calib, tmp_path):
    out = tmp_path / "ds"
    dead = tmp_path / "ds.tmp.999999"        # no such process
    live = tmp_path / f"ds.tmp.{os.getpid()}"  # this test's own process is alive
    for d in (dead, live):
        d.mkdir()
        (d / "frames.npy").write_bytes(b"partial")
    r = sim.raw("dataset", "--calib", calib.path, "--out", out, "--frames", "2", "--magnitude", "8",
                "--seed", "1")
    assert r.returncode == 0, r.stderr
    assert (out / "metadata.json").exists()
    assert not dead.exists()
    assert live.exists()
