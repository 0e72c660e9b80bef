"""pwfs_bound.compare on constructed numbers: a stand-in pwfs-reconstruct returns the truth plus a known
error per path, so each bin's residuals and the gap share (slopes - path) / (slopes - bound) are
known exactly."""
import json
import os
import stat
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
from pwfs_bound import compare

# Per path, the error added to every mode of the truth (RSS over M modes = err * sqrt(M)).
ERR = {"slopes": 4.0, "slopes_gc": 3.0, "hybrid": 2.0}
M = 16


def fake_cli(tmp):
    p = tmp / "fake-reconstruct"
    p.write_text(f"""#!{sys.executable}
import sys, numpy as np
a = dict(zip(sys.argv[1::2], sys.argv[2::2]))
truth = np.load({str(tmp / 'coeffs.npy')!r})[:, :{M}]
err = {ERR!r}[a["--path"]]
np.save(a["--out"], (truth + err).astype(np.float32))
np.save(a["--status-out"], np.zeros(len(truth), np.int32))
""")
    p.chmod(p.stat().st_mode | stat.S_IEXEC)
    return p


def fake_dataset(tmp, n, seed):
    """coeffs.npy (random), rms_nm.npy (1-99 nm, four 25 nm bins of n/4) and dummy frames."""
    coeffs = np.random.default_rng(seed).normal(size=(n, 30)).astype(np.float32)
    np.save(tmp / "coeffs.npy", coeffs)
    np.save(tmp / "rms_nm.npy", np.linspace(1, 99, n).astype(np.float32))
    np.save(tmp / "frames.npy", np.ones((n, 4, 4), np.uint16))
    return coeffs


def test_bins_and_gap_share(tmp_path):
    n = 40
    coeffs = fake_dataset(tmp_path, n, 1)
    bound = coeffs[:, :M] + 1.0                      # the bound: error 1 per mode
    np.save(tmp_path / "b.npy", bound)
    (tmp_path / "b.json").write_text(json.dumps({"kind": "test", "frames": [
        {"index": i, "iterations": i % 7, "reason": "gtol"} for i in range(n)]}))
    cli = fake_cli(tmp_path)
    out = tmp_path / "out"
    assert compare.main(["--data", str(tmp_path), "--bound", str(tmp_path / "b.npy"), "--cli", str(cli),
                         "--out", str(out)]) == 0
    c = json.loads((out / "compare.json").read_text())
    s = np.sqrt(M)
    assert [b["n"] for b in c["bins"]] == [10, 10, 10, 10] and c["n_frames"] == n and c["n_modes"] == M
    for b in c["bins"]:
        assert abs(b["slopes_nm"] - 4 * s) < 1e-4 and abs(b["bound_nm"] - s) < 1e-4
        assert abs(b["gap_share_slopes_gc"] - 1 / 3) < 1e-5 and abs(b["gap_share_hybrid"] - 2 / 3) < 1e-5
    assert c["stop_reasons"] == {"gtol": n} and c["bound_worse_than_slopes_frames"] == 0
    assert os.path.getsize(out / "compare.png") > 0 and "| all | 40 |" in (out / "compare.md").read_text()


def test_common_modes_and_several_bound_files(tmp_path):
    """A bound over more modes than the paths give is compared over the common ones, and two bound
    files on the same dataset count as one."""
    n = 40
    coeffs = fake_dataset(tmp_path, n, 2)
    bound = coeffs[:, :M + 8] + 1.0
    bound[:, M:] += 50.0                              # errors beyond the common modes: ignored
    order = np.arange(n)  # the stand-in CLI answers in the dataset's order
    for name, rows in (("lo", order[:20]), ("hi", order[20:])):
        np.save(tmp_path / f"{name}.npy", bound[rows])
        (tmp_path / f"{name}.json").write_text(json.dumps({"kind": "test", "config": {
            "trace_every": 5}, "frames": [
            {"index": int(i), "iterations": 3, "reason": "gtol"} for i in rows]}))
        # iterates at 0, 5, 10: errors 3, 1, 2 per mode
        tr = coeffs[rows, None, :M] + np.array([3.0, 1.0, 2.0])[None, :, None]
        np.save(tmp_path / f"{name}.trace.npy", tr.astype(np.float32))
    cli = fake_cli(tmp_path)
    out = tmp_path / "out"
    assert compare.main(["--data", str(tmp_path), "--bound",
                         f"{tmp_path / 'lo.npy'},{tmp_path / 'hi.npy'}", "--cli", str(cli),
                         "--out", str(out)]) == 0
    c = json.loads((out / "compare.json").read_text())
    assert c["n_frames"] == n and c["n_modes"] == M
    assert [b["n"] for b in c["bins"]] == [10, 10, 10, 10]
    for b in c["bins"]:
        assert abs(b["bound_nm"] - np.sqrt(M)) < 1e-4
        assert np.allclose(b["trace_nm"], np.array([3, 1, 2]) * np.sqrt(M), atol=1e-4)
    assert c["trace"] == {"every": 5, "n_modes": M, "iterations": [0, 5, 10]}
    assert compare.main(["--data", str(tmp_path), "--bound",
                         f"{tmp_path / 'lo.npy'},{tmp_path / 'hi.npy'}", "--cli", str(cli),
                         "--out", str(out), "--modes", "4"]) == 0
    c = json.loads((out / "compare.json").read_text())
    assert c["n_modes"] == 4 and abs(c["all"]["slopes_nm"] - 8.0) < 1e-4
