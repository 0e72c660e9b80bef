"""python -m pwfs_bound --data DIR --frames N --out FILE.npy [--modes 400] [--calib DIR] [--map]
[--max-iter K]: the ML (MAP with --map) estimate of the first --modes KL coefficients of the first N
frames of a dataset (pwfs_bound/README.md). Writes FILE.npy (float32 [N, modes], nm) and FILE.json
(per frame: iterations, evaluations, start and final loss, stopping reason, seconds). Partial results
go to FILE.partial.npy / FILE.partial.json (atomically, every --save-every frames); a rerun with the
same arguments continues from them. Bad input: one line on stderr, exit status 2, nothing written."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# Parameters a dataset may set on its own (pwfs-sim dataset's detector and photometry options and
# the map statistics); every other one must equal the calibration's.
DATASET_PARAMS = {"fvalue", "rms_min_nm", "rms_max_nm", "zero_point_ph_s_m2_nm", "throughput",
                  "frame_time_s", "em_gain", "read_noise_e", "e_per_adu", "dark_e"}


class BadInput(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise BadInput(message)


def parse(argv):
    ap = _Parser(prog="python -m pwfs_bound", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="dataset directory (pwfs-sim dataset)")
    ap.add_argument("--frames", required=True, type=int, help="estimate the first N frames")
    ap.add_argument("--out", required=True, help="output FILE.npy")
    ap.add_argument("--modes", type=int, default=400, help="KL modes estimated (default 400)")
    ap.add_argument("--calib", help="calibration directory (default: the one the dataset names)")
    ap.add_argument("--map", action="store_true", help="add the Gaussian prior (MAP)")
    ap.add_argument("--model", choices=["kl", "field"], default="kl",
                    help="unknowns: the KL coefficients only (kl), or those and the rest of the "
                    "map on the pupil grid under the maps' own PSD prior (field, needs --map; "
                    "pwfs_bound/phase_prior.py)")
    ap.add_argument("--prior-rms", choices=["fixed", "start", "truth"], default="fixed",
                    help="MAP: the prior as it is (fixed: the dataset's RMS mixture) or scaled per "
                    "frame to the RMS its starting estimate implies (start: empirical Bayes) or to "
                    "the map's true RMS (truth, the dataset's rms_nm.npy: an oracle, field only)")
    ap.add_argument("--prior-data", help="dataset whose coeffs.npy gives the prior variances "
                                         "(default: --data)")
    ap.add_argument("--likelihood", choices=["gaussian", "emccd"], default="gaussian",
                    help="every pixel by the Gaussian approximation, or (emccd) the pixels observed "
                    "at <= 100 ADU by the exact Poisson-gamma-read-noise distribution "
                    "(pwfs_bound/estimate.py)")
    ap.add_argument("--pixels", choices=["all", "valid"], default="all",
                    help="likelihood over all detector pixels or the slopes' valid pixels")
    ap.add_argument("--start", help="FILE.npy [N_frames, >= modes] float32 nm, one row per dataset "
                    "frame: the starting estimates (default the dataset's linear_slopes.npy)")
    ap.add_argument("--max-iter", type=int, default=50, help="L-BFGS iterations per frame")
    ap.add_argument("--gtol", type=float, default=0.05, help="stop at ||whitened gradient|| < gtol")
    ap.add_argument("--indices", help="comma-separated frame indices instead of the first N")
    ap.add_argument("--batch", type=int, default=4, help="frames optimised together")
    ap.add_argument("--save-every", type=int, default=4, help="frames between partial saves")
    ap.add_argument("--trace", type=int, default=0, metavar="K",
                    help="also write FILE.trace.npy: float32 [N, max_iter/K + 1, min(modes, 400)], "
                    "each frame's iterate at iterations 0, K, 2K, ... (the last one carried on)")
    ap.add_argument("--float64", action="store_true", help="optics in float64 (default float32)")
    ap.add_argument("--device", default="auto", help="cpu, cuda or auto (cuda when present)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    return ap.parse_args(argv)


def _resolve(path_str: str, dataset: Path) -> Path | None:
    p = Path(path_str)
    for cand in ([p] if p.is_absolute() else [Path.cwd() / p, ROOT / p, dataset / p]):
        if (cand / "metadata.json").is_file():
            return cand
    return None


def _load_json(path: Path, what: str) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise BadInput(f"{what} {path.parent}: cannot read metadata.json ({e.__class__.__name__})")


def check_inputs(a):
    """Everything validated before anything is written. Returns the resolved configuration."""
    from .optics import params_of, photons
    data = Path(a.data)
    if not (data / "metadata.json").is_file():
        raise BadInput(f"--data {data}: not a dataset directory (no metadata.json)")
    meta = _load_json(data / "metadata.json", "dataset")
    if meta.get("kind") != "pwfs-dataset":
        raise BadInput(f"--data {data}: metadata.json is not a pwfs-dataset's")
    if meta.get("noiseless") or not (data / "frames.npy").is_file():
        raise BadInput(f"--data {data}: no noisy frames.npy (a noiseless dataset?)")
    for f in ("linear_slopes.npy", "frames.npy"):
        if not (data / f).is_file():
            raise BadInput(f"--data {data}: {f} is missing")
    n_total = int(meta.get("n_frames", 0))
    frames = np.load(data / "frames.npy", mmap_mode="r")
    if frames.dtype != np.uint16 or frames.ndim != 3 or frames.shape[0] != n_total:
        raise BadInput(f"--data {data}: frames.npy is {frames.dtype} {frames.shape}, metadata "
                       f"says {n_total} uint16 frames")
    if a.indices:
        try:
            idx = [int(s) for s in a.indices.split(",")]
        except ValueError:
            raise BadInput(f"--indices {a.indices!r}: not a comma-separated list of integers")
        if len(idx) != a.frames:
            raise BadInput(f"--indices lists {len(idx)} frames, --frames says {a.frames}")
        if min(idx) < 0 or max(idx) >= n_total:
            raise BadInput(f"--indices: frame indices must be in [0, {n_total})")
    else:
        if a.frames < 1 or a.frames > n_total:
            raise BadInput(f"--frames {a.frames}: the dataset has {n_total} frames")
        idx = list(range(a.frames))
    cal_ref = meta.get("calibration", {})
    if a.calib:
        calib = Path(a.calib)
        if not (calib / "metadata.json").is_file():
            raise BadInput(f"--calib {calib}: not a calibration directory (no metadata.json)")
    else:
        calib = _resolve(str(cal_ref.get("path", "")), data) if cal_ref.get("path") else None
        if calib is None:
            raise BadInput(f"--data {data}: its calibration {cal_ref.get('path')!r} is not found; "
                           f"give --calib")
    cmeta = _load_json(calib / "metadata.json", "calibration")
    if cmeta.get("kind") != "pwfs-calibration":
        raise BadInput(f"--calib {calib}: metadata.json is not a pwfs-calibration's")
    if cal_ref.get("id") and cmeta.get("calibration_id") != cal_ref["id"]:
        raise BadInput(f"--calib {calib}: calibration {cmeta.get('calibration_id')} is not the "
                       f"dataset's ({cal_ref['id']})")
    pc, pd = params_of(cmeta), params_of(meta)
    diff = [k for k in pc if k not in DATASET_PARAMS and pc[k] != pd.get(k)]
    if diff:
        raise BadInput(f"--calib {calib}: parameters differ from the dataset's: {', '.join(diff)}")
    for f in ("pupil.npy", "kl_modes.npy", "interaction_frame.npy", "reference_frame.npy"):
        if not (calib / f).is_file():
            raise BadInput(f"--calib {calib}: {f} is missing")
    if not 1 <= a.modes <= int(cmeta.get("n_modes", 0)):
        raise BadInput(f"--modes {a.modes}: the calibration has {cmeta.get('n_modes')} modes")
    start = Path(a.start) if a.start else data / "linear_slopes.npy"
    try:
        lin = np.load(start, mmap_mode="r")
    except (OSError, ValueError) as e:
        raise BadInput(f"--start {start}: not a readable .npy ({e})") from None
    if lin.ndim != 2 or lin.shape[0] != n_total or lin.shape[1] < a.modes:
        raise BadInput(f"{'--start' if a.start else '--data'} {start}: {lin.shape} does not cover "
                       f"{n_total} frames x {a.modes} modes")
    if tuple(frames.shape[1:]) != (pc["detector_px"],) * 2:
        raise BadInput(f"--data {data}: frames are {frames.shape[1:]}, the calibration's detector "
                       f"is {pc['detector_px']} px")
    if "magnitude" not in meta:
        raise BadInput(f"--data {data}: metadata.json has no magnitude")
    nph = photons(pd, float(meta["magnitude"]))
    if "photons_per_frame" in meta and abs(nph / float(meta["photons_per_frame"]) - 1) > 1e-5:
        raise BadInput(f"--data {data}: photons_per_frame {meta['photons_per_frame']} does not "
                       f"follow from its parameters ({nph:.6g})")
    prior = None
    if a.map:
        pdir = Path(a.prior_data) if a.prior_data else data
        pf = pdir / "coeffs.npy"
        if not pf.is_file():
            raise BadInput(f"--map: {pf} is missing (the prior variances come from it)")
        prior = pf
    elif a.prior_data:
        raise BadInput("--prior-data needs --map")
    if a.prior_rms != "fixed" and not a.map:
        raise BadInput("--prior-rms needs --map")
    if a.model == "field":
        if not a.map:
            raise BadInput("--model field is a MAP estimate (its prior is the maps' PSD): add --map")
        if a.prior_data:
            raise BadInput("--model field takes its prior from the maps' PSD, not --prior-data")
        if meta.get("source", {}).get("kind") != "phase_screen":
            raise BadInput(f"--model field: the dataset's maps are not pwfs-sim phase screens "
                           f"(source {meta.get('source', {}).get('kind')!r}): their PSD is unknown")
        for k in ("fvalue", "screen_oversize", "rms_min_nm", "rms_max_nm"):
            if k not in pd:
                raise BadInput(f"--data {data}: metadata.json params lack {k}")
        prior = None
    if a.prior_rms == "truth":
        if a.model != "field":
            raise BadInput("--prior-rms truth needs --model field")
        if not (data / "rms_nm.npy").is_file():
            raise BadInput(f"--prior-rms truth: {data}/rms_nm.npy is missing")
    if a.max_iter < 1 or a.batch < 1 or a.save_every < 1 or not a.gtol > 0:
        raise BadInput("--max-iter, --batch, --save-every and --gtol must be positive")
    if a.trace < 0 or (a.trace and a.max_iter % a.trace):
        raise BadInput(f"--trace {a.trace}: must divide --max-iter {a.max_iter}")
    out = Path(a.out)
    if out.suffix != ".npy":
        raise BadInput(f"--out {out}: must end in .npy")
    if not out.parent.is_dir():
        raise BadInput(f"--out {out}: directory {out.parent} does not exist")
    device = a.device
    import torch
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    elif device.startswith("cuda") and not torch.cuda.is_available():
        raise BadInput(f"--device {device}: no CUDA device")
    elif device != "cpu" and not device.startswith("cuda"):
        raise BadInput(f"--device {device}: cpu, cuda or auto")
    config = {
        "dataset": str(data.resolve()), "dataset_id": meta.get("dataset_id"),
        "calibration": str(calib.resolve()), "calibration_id": cmeta.get("calibration_id"),
        "indices": idx, "n_modes": a.modes, "map": bool(a.map),
        "prior": str(prior.resolve()) if prior else None, "max_iter": a.max_iter,
        "gtol": a.gtol, "pixels": a.pixels, "dtype": "float64" if a.float64 else "float32",
        "magnitude": float(meta["magnitude"]), "start": str(start.resolve()),
    }
    if a.prior_rms != "fixed":      # only then, so that earlier partial results still resume
        config["prior_rms"] = a.prior_rms
    if a.trace:
        config["trace_every"] = a.trace
    if a.likelihood != "gaussian":
        config["likelihood"] = a.likelihood
    if a.model != "kl":
        config["model"] = a.model
        config["prior"] = "maps' PSD (fvalue %g, screen %d x pupil)" % (pd["fvalue"],
                                                                       pd["screen_oversize"])
    return config, pd, device, out


def _atomic_save_npy(path: Path, arr):
    tmp = path.with_name(path.name + ".tmp.npy")
    np.save(tmp, arr)
    os.replace(tmp, path)


def _atomic_save_json(path: Path, obj):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def run(a) -> int:
    config, pd, device, out = check_inputs(a)
    import torch
    from .estimate import (LIKELIHOOD, LIKELIHOOD_EMCCD, DetectorModel, Estimator, mixture_rms_nm,
                           prior_scale_from_start, prior_variances)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    sidecar = out.with_suffix(".json")
    part_npy = out.with_name(out.stem + ".partial.npy")
    part_json = out.with_name(out.stem + ".partial.json")
    n, idx = config["n_modes"], config["indices"]
    est = np.full((len(idx), n), np.nan, np.float32)
    K = config.get("trace_every", 0)
    trace = (np.full((len(idx), a.max_iter // K + 1, min(n, 400)), np.nan, np.float32) if K
             else None)
    trace_out = out.with_name(out.stem + ".trace.npy")
    part_trace = out.with_name(out.stem + ".partial.trace.npy")
    records = [None] * len(idx)
    if part_json.is_file() and part_npy.is_file():
        try:
            pj = json.loads(part_json.read_text())
            pa = np.load(part_npy)
            pt = np.load(part_trace) if trace is not None else None
            if pj.get("config") == config and pa.shape == est.shape and (
                    pt is None or pt.shape == trace.shape):
                records = pj["frames"]
                if pt is not None:
                    trace[:] = pt
                for i, r in enumerate(records):
                    if r is not None:
                        est[i] = pa[i]
                print(f"bound: resuming, {sum(r is not None for r in records)}/{len(idx)} frames "
                      f"done", file=sys.stderr)
            else:
                print("bound: partial results are for other arguments; starting afresh",
                      file=sys.stderr)
        except (OSError, ValueError, KeyError):
            print("bound: unreadable partial results; starting afresh", file=sys.stderr)
    data = Path(config["dataset"])
    frames = np.load(data / "frames.npy", mmap_mode="r")
    lin = np.load(config["start"], mmap_mode="r")
    det = DetectorModel.from_params(pd, config["magnitude"])
    det.likelihood = config.get("likelihood", "gaussian")
    field = config.get("model") == "field"
    prior = prior_variances(config["prior"]) if config["prior"] and not field else None
    t0 = time.perf_counter()
    map_prior = None
    if field:
        from .phase_prior import MapPrior
        map_prior = MapPrior(config["calibration"], n, pd["fvalue"], pd["screen_oversize"],
                             device=device)
        rms_true = np.load(data / "rms_nm.npy") if config.get("prior_rms") == "truth" else None
    estimator = Estimator(config["calibration"], n, det, prior_var=prior,
                          dtype=torch.float64 if a.float64 else torch.float32, device=device,
                          max_iter=a.max_iter, gtol=a.gtol, pixels=config["pixels"],
                          map_prior=map_prior, keep_trace=trace is not None)
    setup_s = time.perf_counter() - t0
    todo = [i for i, r in enumerate(records) if r is None]
    kind = "MAP, field" if field else ("MAP" if prior is not None else "ML")
    print(f"bound: {len(todo)} frames to estimate ({n} modes, {kind},"
          f" {config['dtype']} on {device}); set-up {setup_s:.1f} s", file=sys.stderr)
    since_save = 0
    t_run = time.perf_counter()
    done_now = 0
    for s in range(0, len(todo), a.batch):
        rows = todo[s:s + a.batch]
        fi = [idx[i] for i in rows]
        start_rows = np.asarray(lin[fi], np.float64)
        scale, r_nm = None, None
        if field:
            mode = config.get("prior_rms", "fixed")
            if mode == "truth":
                r_nm = np.asarray(rms_true[fi], np.float64)
            elif mode == "start":
                r_nm = map_prior.scale_from_start(start_rows)
            else:
                r_nm = np.full(len(fi), mixture_rms_nm(pd["rms_min_nm"], pd["rms_max_nm"]))
        elif config.get("prior_rms") == "start":
            scale = prior_scale_from_start(start_rows, prior[:n])
        c, res = estimator.estimate(np.asarray(frames[fi]), start_rows, scale, r_nm)
        for j, i in enumerate(rows):
            est[i] = c[j].astype(np.float32)
            if trace is not None:
                iters = [t[0] for t in estimator.trace[j]]
                for m in range(trace.shape[1]):
                    last = max(k for k, it in enumerate(iters) if it <= m * K)
                    trace[i, m] = estimator.trace[j][last][2][:trace.shape[2]]
            r = res[j]
            records[i] = {"index": fi[j], "iterations": r.iterations, "evaluations": r.evaluations,
                          "loss_start": r.loss_start, "loss_final": r.loss_final,
                          "grad_norm": r.grad_norm, "reason": r.reason, "seconds": r.seconds}
            if r_nm is not None:
                records[i]["prior_rms_nm"] = float(r_nm[j])
        done_now += len(rows)
        since_save += len(rows)
        el = time.perf_counter() - t_run
        left = len(todo) - done_now
        print(f"bound: {len(idx) - left}/{len(idx)} frames, {el / done_now:.1f} s/frame, "
              f"iterations {[res[j].iterations for j in range(len(rows))]}, "
              f"~{left * el / done_now:.0f} s left", file=sys.stderr)
        if since_save >= a.save_every and left > 0:
            _atomic_save_npy(part_npy, est)
            if trace is not None:
                _atomic_save_npy(part_trace, trace)
            _atomic_save_json(part_json, {"config": config, "frames": records})
            since_save = 0
    secs = [r["seconds"] for r in records]
    its = [r["iterations"] for r in records]
    _atomic_save_npy(out, est)
    if trace is not None:
        _atomic_save_npy(trace_out, trace)
    _atomic_save_json(sidecar, {
        "kind": "pwfs-bound-estimate", "config": config,
        "likelihood": LIKELIHOOD if det.likelihood == "gaussian" else LIKELIHOOD_EMCCD,
        "optimiser": "batched L-BFGS (memory 10) in whitened coordinates, Armijo backtracking; "
                     "stop at ||grad_z|| < gtol, NLL decrease < 1e-6, failed line search or max_iter",
        "device": device, "torch_threads": torch.get_num_threads(), "setup_s": setup_s,
        "mean_seconds_per_frame": float(np.mean(secs)), "mean_iterations": float(np.mean(its)),
        "frames": records})
    for p in (part_npy, part_json, part_trace):
        if p.exists():
            p.unlink()
    print(f"bound: wrote {out} ({len(idx)} x {n}) and {sidecar}; {np.mean(secs):.2f} s/frame, "
          f"{np.mean(its):.1f} iterations on average", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    try:
        a = parse(sys.argv[1:] if argv is None else argv)
        return run(a)
    except BadInput as e:
        print(f"bound: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
