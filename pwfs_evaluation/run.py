"""One evaluation, start to end: check the inputs against each other, run every reconstructor over
every test set (Evaluation), summarise (Summary), draw, write the report into place."""
import hashlib
import json
import os
import shutil
import tempfile
import time

import numpy as np

from pwfs_formats import load_exported, model_hash, read_manifest

from . import clib, figures, models, report, summary, testsets
from .records import Evaluation, InputError, log


class Cache:
    """The slow outputs (torch and C over whole test sets), keyed by what they depend on."""

    def __init__(self, root):
        self.root = root

    def _path(self, key):
        h = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
        return os.path.join(self.root, h[:32] + ".npy")

    def get(self, key, make):
        if not self.root:
            return make()
        p = self._path(key)
        if os.path.isfile(p):
            try:
                return np.load(p)
            except (OSError, ValueError):
                pass
        v = make()
        if v is not None:
            os.makedirs(self.root, exist_ok=True)
            tmp = p + f".{os.getpid()}.tmp.npy"
            np.save(tmp, v)
            os.replace(tmp, p)
        return v


def _check_calibration(manifest, model_dir, calib, calib_dir):
    from pwfs_codegen.fingerprint import mismatch as fingerprint_mismatch
    prov = manifest.get("provenance") or {}
    named = {v for v in (prov.get("calibration_sha256"), prov.get("calibration_id")) if v}
    fp = manifest.get("calibration_fingerprint")
    if fp is not None:
        # The fingerprint survives rounding and recomputation (another machine, a newer simulator
        # that gives the same numbers): it decides, not the ids.
        why = fingerprint_mismatch(fp, calib_dir)
        if why:
            raise InputError(f"{calib_dir} is not the calibration model {model_dir} was trained on: {why}")
    elif named and not (named & calib.identities):
        raise InputError(f"model {model_dir} was trained with calibration "
                         f"{(prov.get('calibration_id') or prov.get('calibration_sha256'))[:16]}, but "
                         f"{calib_dir} is calibration {(calib.id or calib.metadata_sha256)[:16]}")


def _main_cnn(args, manifest, mhash, work):
    """(CNN, checkpoint or None, source): the run's checkpoint, which must export to the model, or
    a network built from the model's tensors."""
    from pwfs_trainer.export import export_model
    if not args.run:
        return models.load_manifest_cnn(args.model, "CNN"), None, "manifest"
    cnn, ck = models.load_run(args.run, "CNN")
    export_model(os.path.join(args.run, "best.pt"), os.path.join(work, "model"), name=manifest.get("name"),
                 onnx=False, calib_dir=args.calib)
    if model_hash(os.path.join(work, "model")) != mhash:
        raise InputError(f"{args.run}/best.pt does not export to {args.model} (another run, or "
                         f"re-trained since the export: make export-model)")
    shutil.rmtree(os.path.join(work, "model"))
    return cnn, ck, "checkpoint"


def _ridge(args, main_cnn, calib, n_modes):
    """(Ridge or None, note): the ridge baseline on the main run's training set."""
    from pwfs_trainer import data
    from pwfs_trainer import ridge as ridge_mod
    tr_dir = args.train or main_cnn.train_cond.get("dir")
    va_dir = args.val or ((main_cnn.log.get("provenance") or {}).get("val") or {}).get("dir")
    if not (tr_dir and os.path.isfile(os.path.join(tr_dir, "metadata.json"))):
        return None, f"no ridge baseline: the training set {tr_dir or '(unknown: give --train)'} is not there"
    try:
        tr = data.open_dataset(tr_dir, calib)
        have_val = va_dir and os.path.isfile(os.path.join(va_dir, "metadata.json"))
        va = data.open_dataset(va_dir, calib) if have_val else None
    except data.CalibrationMismatch as e:
        raise InputError(str(e)) from None
    cache = args.ridge_cache or (os.path.join(args.run, f"ridge_n{n_modes}.npz") if args.run else None)
    rg = ridge_mod.fit_cached(cache, tr, calib, n_modes, va, log=log)
    rg.info["train_dir"] = os.path.abspath(tr_dir)
    return rg, None


def evaluate(args):
    """Every reconstructor over every test set of args (the CLI's options): an Evaluation."""
    from pwfs_trainer import data
    t0 = time.time()
    if not os.path.isfile(os.path.join(args.model, "manifest.json")):
        raise InputError(f"{args.model}: no manifest.json (export the model first: make export-model)")
    try:
        calib = data.open_calibration(args.calib)
    except (FileNotFoundError, ValueError) as e:
        raise InputError(str(e)) from None
    manifest = read_manifest(args.model)
    mhash = model_hash(args.model)
    _check_calibration(manifest, args.model, calib, args.calib)
    n_modes = int(manifest["n_modes"])

    work = tempfile.mkdtemp(prefix="work-", dir=args.tmp_root)
    main_cnn, ck, cnn_source = _main_cnn(args, manifest, mhash, work)
    compares = []
    for spec in args.compare or []:
        label, _, rd = spec.partition("=")
        if not rd:
            raise InputError(f"--compare {spec}: expected LABEL=RUN_DIR")
        compares.append(models.load_run(rd, label)[0])
    residual = manifest.get("cnn_output") == "residual"
    for c in [main_cnn] + compares:
        c.attach_base(args.calib)
    g_mode, g_sched, gain_note = models.gain_baselines(main_cnn, ck, manifest, load_exported(args.model)[1],
                                                       calib, n_modes, args.train)
    lin = None
    if g_sched is not None:
        from pwfs_trainer.gains import SlopesLinear
        lin = SlopesLinear(args.calib, n_modes)

    cinfo = None
    if not args.no_c:
        cinfo = clib.c_build_info(args.cli, args.c_header)
        clib.check_build(cinfo, args.cli, args.model, mhash, args.calib)

    # The C library is held to the model at its own precision: a reduced-precision build (the library's
    # default: bf16 convs and weights) against PyTorch with the same roundings, to float32 rounding.
    ref_cnn = main_cnn
    if cinfo is not None and (cinfo["storage"] or "fp32", cinfo["conv_precision"]) != ("fp32", "fp32"):
        ref_cnn = models.load_manifest_cnn(args.model, "CNN", precision=(cinfo["storage"], cinfo["conv_precision"]))
        ref_cnn.attach_base(args.calib)
    tests = testsets.open_tests(args.test, calib, n_modes, args.max_frames)
    rg, ridge_note = (None, None) if args.no_ridge else _ridge(args, main_cnn, calib, n_modes)

    import torch
    torch.set_num_threads(args.threads)
    device = torch.device("cuda" if (args.device == "auto" and torch.cuda.is_available()) else
                          ("cpu" if args.device == "auto" else args.device))
    cache = Cache(None if args.no_cache else args.cache)
    for t in tests:
        log(f"{t.name}: {t.n} frames (magnitude {t.magnitude}, f-value {t.fvalue})")
        frames = t.ds.frames[:t.n]
        lit = np.asarray(frames).reshape(t.n, -1).sum(1, dtype=np.float64) > 0     # no flux: no input

        def masked(fn, frames=frames, lit=lit):
            """fn on the frames with flux; NaN rows (left out below) for the others."""
            if lit.all():
                return fn(frames)
            out = np.full((len(lit), n_modes), np.nan)
            if lit.any():
                out[lit] = fn(np.asarray(frames)[lit])
            return out

        key = {"ds": t.ds.metadata_sha256, "n": t.n, "frames": t.ds.frames_kind, "n_modes": n_modes}
        est = {}
        if t.ds.linear_slopes is not None:
            est["linear"] = np.asarray(t.ds.linear_slopes[:t.n, :n_modes], np.float64)
        else:
            t.notes.append("no linear_slopes.npy: no simulator slopes baseline")
        est["cnn_torch"] = cache.get({**key, "cnn": ref_cnn.ident, "v": 1},
                                     lambda: masked(lambda f: ref_cnn.predict(f, device)))
        for c in compares:
            est["cnn:" + c.label] = cache.get({**key, "cnn": c.ident, "v": 1},
                                              lambda c=c: masked(lambda f: c.predict(f, device)))
        if lin is not None:
            def lin_est(f):
                return np.concatenate([lin(torch.from_numpy(np.asarray(f[i:i + 256], np.float32))).numpy()
                                       for i in range(0, len(f), 256)])

            def sched_est(f):      # the table's flux axis (if any) needs each frame's slopes scale
                return np.concatenate([g_sched.apply(*lin.with_scale(torch.from_numpy(np.asarray(f[i:i + 256], np.float32))))
                                       .numpy() for i in range(0, len(f), 256)])
            chat = masked(lin_est)
            est["gain_sched"] = masked(sched_est).astype(np.float64)
            if g_mode is not None:
                est["gain_mode"] = g_mode.apply(chat.astype(np.float32)).astype(np.float64)
        has_frame_r = os.path.isfile(os.path.join(args.calib, "reconstructor_frame.npy"))
        if cinfo is not None:
            fpath = os.path.join(t.dir, "frames.npy" if t.ds.frames_kind == "noisy" else "frames_noiseless.npy")
            if t.n < len(t.ds):
                fpath = os.path.join(work, "frames.npy")
                np.save(fpath, np.ascontiguousarray(frames))
            paths = [("hybrid" if residual else "cnn", "cnn_c"), ("slopes", "slopes_c"), ("frame", "frame")]
            if manifest.get("linear_base"):
                paths.append(("slopes_gc", "sched_c"))
            for path, k in paths:
                def make(path=path):
                    m, st = clib.run_c(args.cli, fpath, path, args.c_threads, work)
                    m[st != 0] = np.nan                 # refused frames (saturated, no flux)
                    return m
                est[k] = cache.get({**key, "c": cinfo["build_hash"], "path": path, "v": 1}, make)[:, :n_modes]
            if has_frame_r:
                fr = masked(lambda f: models.frame_reconstructor_numpy(args.calib, f, n_modes))
                both = np.isfinite(fr).all(1) & np.isfinite(est["frame"]).all(1)
                t.checks["frame_c_vs_numpy_max_coeff_nm"] = float(
                    np.max(np.abs(fr[both] - est["frame"][both]), initial=0))
        elif has_frame_r:
            est["frame"] = masked(lambda f: models.frame_reconstructor_numpy(args.calib, f, n_modes))
        else:
            t.notes.append("no reconstructor_frame.npy in the calibration: no full-frame baseline")
        if rg is not None:
            est["ridge"] = masked(lambda f: rg.predict(f, calib))
        keep = np.ones(t.n, bool)
        for v in est.values():
            keep &= np.isfinite(v).all(1)
        if not keep.all():
            t.notes.append(f"{int((~keep).sum())} of {t.n} frames without a valid output (no flux, or "
                           f"refused by the C library: saturated, no flux in the pupils): left out of "
                           f"every number and curve")
            t.keep(keep)
        for k, v in est.items():
            t.add(k, v[keep])
        t.add("cnn", t.est["cnn_c"] if "cnn_c" in t.est else t.est["cnn_torch"])
    shutil.rmtree(work, ignore_errors=True)
    return Evaluation(tests=tests, main=main_cnn, compares=compares, cinfo=cinfo, ridge=rg, ridge_note=ridge_note,
                      n_modes=n_modes, manifest=manifest, model_hash=mhash, model_dir=args.model, calib=calib,
                      cnn_source=cnn_source, seconds=time.time() - t0, gain_note=gain_note, residual=residual,
                      device=str(device))


def _install(tmp, out):
    """tmp -> out atomically enough: out is either the old report or the new one, never half of one."""
    old = None
    if os.path.exists(out):
        old = out.rstrip("/") + f".old-{os.getpid()}"
        os.rename(out, old)
    os.rename(tmp, out)
    if old:
        shutil.rmtree(old, ignore_errors=True)


def run(args):
    """The report of args in args.out (report.md, metrics.json, figures): its Summary."""
    tmp = args.tmp_root = os.path.abspath(args.out).rstrip("/") + f".tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    try:
        E = evaluate(args)
        M = summary.summarize(E)
        figs = figures.draw_all(E, M, tmp, calib_dir=args.calib)
        M.figures = [f["file"] for f in figs if f.get("file")]
        M.not_drawn = {f["title"]: f["note"] for f in figs if not f.get("file")}
        with open(os.path.join(tmp, "metrics.json"), "w") as f:
            json.dump(M.as_dict(), f, indent=2, default=lambda o: o.item() if hasattr(o, "item") else str(o))
            f.write("\n")
        report.write_report(os.path.join(tmp, "report.md"), E, M, figs)
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        _install(tmp, args.out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return M
