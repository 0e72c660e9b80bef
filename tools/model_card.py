"""The numbers of a released model's card, measured through the C library.

    python tools/model_card.py --model DIR --cli build/bin/pwfs-reconstruct --test DIR [--test DIR ...]
        --out CARD.json [--markdown TABLE.md]

For each test set (a pwfs-sim dataset: frames.npy, coeffs.npy, rms_nm.npy, metadata.json) runs the
built library's `hybrid`, `slopes_gc` and `slopes` paths (the CLI must be built from --model) and
writes, per set: the mean residual RSS over the model's modes of each path over all frames, in 25 nm
RMS bins from 0 to 200 nm, and in the 145-155 nm window, with the ratios of the hybrid to the two
linear paths. tests/python/test_released_model.py checks a fresh set against
c_library["m8_p2.0_145_155nm"]["ratio_hybrid_slopes"].
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from pwfs_evaluation.clib import c_build_info  # noqa: E402
from pwfs_evaluation.metrics import rss_residual  # noqa: E402
from pwfs_formats import model_hash, open_dataset, read_manifest  # noqa: E402

PATHS = ("hybrid", "slopes_gc", "slopes")
BINS_NM = [(lo, lo + 25.0) for lo in range(0, 200, 25)]


def run_path(cli, frames, path, tmp):
    out = os.path.join(tmp, f"{path}.npy")
    r = subprocess.run([cli, "--frames", frames, "--out", out, "--path", path, "--threads", "2"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"model_card: {cli} --path {path}: {r.stderr.strip().splitlines()[-1]}")
    return np.load(out).astype(np.float64)


def stats(res, sel):
    n = int(sel.sum())
    d = {"n": n}
    for p in PATHS:
        d[f"{p}_nm"] = float(res[p][sel].mean()) if n else None
    if n:
        d["ratio_hybrid_slopes"] = d["hybrid_nm"] / d["slopes_nm"]
        d["ratio_hybrid_slopes_gc"] = d["hybrid_nm"] / d["slopes_gc_nm"]
    return d


def measure(cli, test_dir, n_modes):
    ds = open_dataset(test_dir, frames="noisy")
    meta, truth, rms = ds.metadata, np.asarray(ds.coeffs), np.asarray(ds.rms_nm, np.float64)
    with tempfile.TemporaryDirectory() as tmp:
        res = {p: rss_residual(run_path(cli, os.path.join(test_dir, "frames.npy"), p, tmp), truth, n_modes)
               for p in PATHS}
    return {"magnitude": meta["magnitude"], "fvalue": ds.params["fvalue"], "seed": meta["seed"],
            "all": stats(res, np.ones(len(rms), bool)),
            "bins_25nm": [dict(lo_nm=lo, hi_nm=hi, **stats(res, (rms >= lo) & (rms < hi))) for lo, hi in BINS_NM],
            "window_145_155nm": stats(res, (rms >= 145) & (rms <= 155))}


def markdown(card):
    lines = ["| test set | frames | hybrid | slopes_gc | slopes | hybrid / slopes | hybrid / slopes_gc | "
             "145-155 nm: hybrid / slopes | worst 25 nm bin, hybrid / slopes |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, t in card["c_library"]["tests"].items():
        a, w = t["all"], t["window_145_155nm"]
        worst = max((b for b in t["bins_25nm"] if b["n"]), key=lambda b: b["ratio_hybrid_slopes"])
        lines.append(f"| {name} | {a['n']} | {a['hybrid_nm']:.2f} | {a['slopes_gc_nm']:.2f} | {a['slopes_nm']:.2f} | "
                     f"{a['ratio_hybrid_slopes']:.3f} | {a['ratio_hybrid_slopes_gc']:.3f} | "
                     f"{w['ratio_hybrid_slopes']:.3f} (n = {w['n']}) | {worst['ratio_hybrid_slopes']:.3f} "
                     f"({worst['lo_nm']:.0f}-{worst['hi_nm']:.0f} nm) |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python tools/model_card.py", description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--cli", default=os.path.join(ROOT, "build", "bin", "pwfs-reconstruct"))
    ap.add_argument("--test", action="append", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--markdown", default=None)
    a = ap.parse_args(argv)
    info = c_build_info(a.cli)
    mh = model_hash(a.model)
    if info["model_sha256"] != mh:
        raise SystemExit(f"model_card: {a.cli} is built from another model ({info['model_sha256'][:16]}, "
                         f"not {mh[:16]}): make generate all MODEL={a.model}")
    n_modes = read_manifest(a.model)["n_modes"]
    tests = {os.path.basename(os.path.normpath(t)): measure(a.cli, t, n_modes) for t in a.test}
    card = {"model_sha256": mh, "n_modes": n_modes,
            "c_library": {"tests": tests, "m8_p2.0_145_155nm": tests["test_m8_p2.0"]["window_145_155nm"]}}
    tmp = a.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(card, f, indent=1)
        f.write("\n")
    os.replace(tmp, a.out)
    if a.markdown:
        with open(a.markdown, "w") as f:
            f.write(markdown(card))
    print(markdown(card))
    return 0


if __name__ == "__main__":
    sys.exit(main())
