"""Training data from what the closed loop sees:

    python -m pwfs_loop.residual_data --out DIR [--seeing 0.6,1.0,1.4] [--magnitudes 8,10] [--gains 0.4]
        [--steps N] [--transient-steps T] [--every K] [--seeds 1000,1001] [--reconstructor NAME]
        [--loop-config FILE] [--calib DIR] [--runtime-so F] [--sim-so F] [--sim PWFS_SIM]
        [--threads T] [--probe-steps N] [--dry-run]

Runs one closed loop per (seed, seeing, magnitude, gain), each driven by the model's slopes_gc path
(slopes where it has none) and recording the residual map its WFS sees every K steps after the
transient (`pwfs-loop --record-residuals`), concatenates the maps of the loops that did not diverge
into DIR/residual_maps_nm.npy, and makes them a noiseless dataset in DIR with
`pwfs-sim dataset --maps` (the trainer draws fresh detector noise per epoch from its noiseless frames).
Resumable: each run's maps (DIR/runs/<run>.npy) and loop output (DIR/runs/<run>/) are kept and reused
when complete for the same configuration and library. Progress and the expected time on stderr;
--dry-run stops after the estimate. Seeds are 1000 and up: the study, the demo and the tests use
smaller ones (pwfs_loop/README.md).
"""
import os

# BLAS on one thread: the loops' DM products then give the same bits on any machine load.
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from .config import ROOT, ConfigError, load  # noqa: E402

PROG = "pwfs-loop-data"
MARKER = "loop_data.json"
MAPS = "residual_maps_nm.npy"
RUNS_INDEX = "loop_runs.json"
# Seeds of the loop-data runs: at least this, so that none is the study's (pwfs_loop/study.json: 1), the
# demo's (1) or a test's.
FIRST_SEED = 1000
DEFAULTS = {"seeing_arcsec": [0.6, 1.0, 1.4], "magnitudes": [8.0, 10.0], "gains": [0.4], "steps": 600,
            "transient_steps": 100, "every": 10, "seeds": [1000, 1001], "reconstructor": None,
            "threads": 2, "probe_steps": 10}
# The dataset's files as pwfs-sim writes them; metadata.json moves into DIR last.
DATASET_FILES = ("frames_noiseless.npy", "coeffs.npy", "rms_nm.npy", "rss_nm.npy", "linear_slopes.npy",
                 "pupil_flux_fraction.npy")


def _fmt(x) -> str:
    return f"{x:g}"


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


class Run:
    """One recorded loop: its configuration, its maps file and its pwfs-loop output directory."""

    def __init__(self, spec, base_over, out: Path, seed, seeing, magnitude, gain, rec):
        self.seed, self.seeing, self.magnitude, self.gain, self.rec = seed, seeing, magnitude, gain, rec
        self.name = f"seed{seed}_seeing{_fmt(seeing)}_mag{_fmt(magnitude)}_g{_fmt(gain)}"
        self.dir = out / "runs" / self.name
        self.maps = out / "runs" / f"{self.name}.npy"
        over = dict(base_over, **{
            "steps": spec["steps"], "transient_steps": spec["transient_steps"], "seed": seed, "threads": 1,
            "reconstructors": [rec], "atmosphere.seeing_arcsec": seeing, "wfs.magnitude": magnitude,
            "controller.gain": gain, "record_residuals": str(self.maps), "record_every": spec["every"],
            "record_reconstructor": rec})
        self.cfg = load(spec["loop_config"], over)

    def expected_config(self) -> dict:
        from .atmosphere import seeing_to_r0
        cfg = copy.deepcopy(self.cfg)
        cfg["atmosphere"]["r0_m"] = seeing_to_r0(cfg["atmosphere"]["seeing_arcsec"])
        cfg.pop("threads")
        return json.loads(json.dumps(cfg))

    def done(self, build_hash):
        """Its summary when the run is complete for this configuration and library (maps included)."""
        try:
            s = json.loads((self.dir / "summary.json").read_text())
        except (OSError, ValueError):
            return None
        cfg = dict(s.get("config", {}))
        cfg.pop("threads", None)
        if cfg != self.expected_config() or s.get("runtime", {}).get("build_hash") != build_hash:
            return None
        try:
            n = np.load(self.maps, mmap_mode="r").shape[0]
        except (OSError, ValueError):
            return None
        return s if n == s.get("record", {}).get("n_maps") else None


def _floats(v):
    return [float(x) for x in v.split(",")]


def _ints(v):
    return [int(x) for x in v.split(",")]


def check_spec(spec):
    for k in ("seeing_arcsec", "magnitudes", "gains", "seeds"):
        if not spec[k]:
            raise ConfigError(f"--{k.split('_')[0]}: empty list")
        if len(set(spec[k])) != len(spec[k]):
            raise ConfigError(f"--{k.split('_')[0]} names a value twice: {spec[k]}")
    study_seed = json.loads((ROOT / "pwfs_loop" / "study.json").read_text())["seed"]
    for s in spec["seeds"]:
        if s < FIRST_SEED or s == study_seed:
            raise ConfigError(f"seed {s}: loop-data seeds are {FIRST_SEED} and up, apart from the study's "
                              f"({study_seed}), the demo's and the tests'")
    for k, lo in (("steps", 1), ("transient_steps", 0), ("every", 1), ("threads", 1), ("probe_steps", 2)):
        if spec[k] < lo:
            raise ConfigError(f"--{k.replace('_', '-')} must be >= {lo}, not {spec[k]}")
    if spec["transient_steps"] > spec["steps"] // 2:
        raise ConfigError(f"--transient-steps {spec['transient_steps']} is more than half of --steps "
                          f"{spec['steps']} (pwfs-loop would shorten it)")


def prepare(spec, out: Path):
    """Everything checked before anything is written. Returns (runs, build hash, reconstructor)."""
    from .run import _check_inputs
    from .runtime import Runtime
    check_spec(spec)
    base_over = {k: spec[k] for k in ("calib", "runtime_so", "sim_so") if spec[k] is not None}
    base = load(spec["loop_config"], dict(base_over, threads=1))
    info = _check_inputs(base)
    rt = Runtime(base["runtime_so"])
    try:
        paths = set(rt.paths)
    finally:
        rt.close()
    rec = spec["reconstructor"] or ("slopes_gc" if "slopes_gc" in paths else "slopes")
    if rec not in paths:
        raise ConfigError(f"reconstructor {rec!r}: the model in {base['runtime_so']} has no such path")
    if not Path(spec["sim"]).is_file():
        raise ConfigError(f"pwfs-sim {spec['sim']} is missing (make build/bin/pwfs-sim)")
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MARKER).is_file())):
        raise ConfigError(f"--out {out} exists and is not an earlier {PROG} output (no {MARKER})")
    runs = [Run(spec, base_over, out, seed, s, m, g, rec)
            for seed in spec["seeds"] for s in spec["seeing_arcsec"] for m in spec["magnitudes"]
            for g in spec["gains"]]
    return runs, info.get("build_hash"), base, rec


def probe(spec, base, rec):
    """(seconds per loop step, seconds to start a run, seconds per pwfs-sim --maps frame, its start-up),
    measured on a short recorded loop and its maps."""
    from .run import run
    tmp = Path(tempfile.mkdtemp(prefix="pwfs-loop-data-probe-"))
    try:
        n = spec["probe_steps"]
        cfg = load(spec["loop_config"], {
            "calib": base["calib"], "runtime_so": base["runtime_so"], "sim_so": base["sim_so"], "steps": n,
            "transient_steps": n // 2, "seed": spec["seeds"][0], "threads": 1, "reconstructors": [rec],
            "atmosphere.seeing_arcsec": spec["seeing_arcsec"][0], "wfs.magnitude": spec["magnitudes"][0],
            "controller.gain": spec["gains"][0], "record_residuals": str(tmp / "maps.npy"),
            "record_every": 1})
        t0 = time.perf_counter()
        s = run(cfg, tmp / "loop", log=lambda m: None)
        wall = time.perf_counter() - t0
        step_s = s["timing"]["wall_s"] / max(1, n)
        t0 = time.perf_counter()
        ds = _make_dataset(spec, base, tmp / "maps.npy", tmp / "ds", quiet=True)
        sim_wall = time.perf_counter() - t0
        meta = json.loads((ds / "metadata.json").read_text())
        frame_s = meta["timing_s"]["total"] / max(1, meta["n_frames"])
        return step_s, max(0.0, wall - s["timing"]["wall_s"]), frame_s, max(0.0, sim_wall - meta["timing_s"]["total"])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _make_dataset(spec, base, maps: Path, out: Path, quiet=False):
    cmd = [str(spec["sim"]), "dataset", "--calib", base["calib"], "--out", str(out), "--maps", str(maps),
           "--noiseless", "--seed", str(spec["seeds"][0]), "--threads", str(spec["threads"])]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {r.returncode}: {r.stderr.strip()[-2000:]}")
    if not quiet and r.stderr.strip():
        _log("  " + r.stderr.strip().splitlines()[-1])
    return out


def _save_atomic(path: Path, arr):
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.npy")
    np.save(tmp, arr)
    os.replace(tmp, path)


def _write_json(path: Path, obj):
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def _dataset_done(out: Path, maps_sha256: str, base, seed) -> bool:
    try:
        meta = json.loads((out / "metadata.json").read_text())
    except (OSError, ValueError):
        return False
    src = meta.get("source", {})
    return (src.get("kind") == "maps" and src.get("sha256") == maps_sha256 and meta.get("seed") == seed
            and meta.get("calibration", {}).get("path") == base["calib"] and meta.get("noiseless") is True)


def _sha256(path: Path) -> str:
    import hashlib
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def main_run(spec, out: Path, dry_run=False) -> int:
    from .run import run
    runs, build_hash, base, rec = prepare(spec, out)
    left = [r for r in runs if r.done(build_hash) is None]
    n_maps_run = (spec["steps"] - spec["transient_steps"]) // spec["every"]   # >= 1: load() checks it
    _log(f"{PROG}: {len(runs)} loop runs ({len(left)} to run) of {spec['steps']} steps, reconstructor {rec}, "
         f"{n_maps_run} maps each (every {spec['every']} steps after {spec['transient_steps']})")
    if left or not (out / "metadata.json").is_file():
        step_s, start_s, frame_s, sim_start_s = probe(spec, base, rec)
        total_maps = len(runs) * n_maps_run
        est = len(left) * (spec["steps"] * step_s + start_s) + total_maps * frame_s / spec["threads"] + sim_start_s
        _log(f"{PROG}: measured {1e3 * step_s:.0f} ms per loop step, {start_s:.1f} s to start a run, "
             f"{1e3 * frame_s:.0f} ms per --maps frame per thread ({spec['threads']} threads); "
             f"expected at most {est / 60:.1f} min for what is left")
    if dry_run:
        return 0
    out.mkdir(parents=True, exist_ok=True)
    (out / "runs").mkdir(exist_ok=True)
    _write_json(out / MARKER, dict(spec, reconstructor=rec))
    t_all = time.perf_counter()
    for r in left:
        t0 = time.perf_counter()
        s = run(copy.deepcopy(r.cfg), r.dir, log=lambda m: None)
        res = s["reconstructors"][rec]
        _log(f"  run {runs.index(r) + 1}/{len(runs)} {r.name}: {s['record']['n_maps']} maps, residual "
             f"{res['residual_nm_mean']:.1f} nm{' (DIVERGED)' if res['diverged'] else ''}, "
             f"{time.perf_counter() - t0:.0f} s")
    # concatenate, in the order of the runs, the maps of the loops that held
    index, parts, at = [], [], 0
    for r in runs:
        s = r.done(build_hash)
        if s is None:
            raise RuntimeError(f"run {r.name} is not complete after running it")
        res = s["reconstructors"][rec]
        used = not res["diverged"]
        n = s["record"]["n_maps"] if used else 0
        index.append({"run": r.name, "seed": r.seed, "seeing_arcsec": r.seeing, "magnitude": r.magnitude,
                      "gain": r.gain, "reconstructor": rec, "diverged": res["diverged"], "used": used,
                      "first_map": at, "n_maps": n, "steps": s["record"]["steps"] if used else [],
                      "residual_nm_mean": res["residual_nm_mean"], "strehl_h_long": res["strehl_h_long"]})
        if used:
            parts.append(np.load(r.maps))
        else:
            _log(f"  {r.name} diverged: its maps are left out")
        at += n
    if not parts:
        raise RuntimeError("every loop diverged: no maps")
    maps = np.concatenate(parts)
    maps_file = out / MAPS
    if not (maps_file.is_file() and np.load(maps_file, mmap_mode="r").shape == maps.shape
            and np.array_equal(np.load(maps_file), maps)):
        _save_atomic(maps_file, maps)
    sha = _sha256(maps_file)
    if _dataset_done(out, sha, base, spec["seeds"][0]):
        _log(f"{PROG}: {out} is complete ({maps.shape[0]} frames)")
        return 0
    # pwfs-sim writes whole directories; its files then move into DIR beside runs/, metadata.json last
    (out / "metadata.json").unlink(missing_ok=True)
    stage = out / ".dataset"
    _log(f"{PROG}: pwfs-sim dataset --maps ({maps.shape[0]} maps) ...")
    _make_dataset(spec, base, maps_file, stage)
    _write_json(out / RUNS_INDEX, {"maps": MAPS, "runs": index})
    for f in DATASET_FILES:
        os.replace(stage / f, out / f)
    os.replace(stage / "metadata.json", out / "metadata.json")
    shutil.rmtree(stage, ignore_errors=True)
    _log(f"{PROG}: wrote {maps.shape[0]} noiseless frames to {out} in {(time.perf_counter() - t_all) / 60:.1f} min")
    return 0


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        print(f"{PROG}: {message}", file=sys.stderr)
        sys.exit(2)


def main(argv=None):
    ap = _Parser(prog="python -m pwfs_loop.residual_data", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeing", type=_floats, help="seeing at 500 nm, arcsec, comma list")
    ap.add_argument("--magnitudes", type=_floats)
    ap.add_argument("--gains", type=_floats)
    ap.add_argument("--steps", type=int, help="loop steps per run, transient included")
    ap.add_argument("--transient-steps", type=int)
    ap.add_argument("--every", type=int, help="record a map every K steps after the transient")
    ap.add_argument("--seeds", type=_ints, help=f"loop seeds (>= {FIRST_SEED}), one set of runs each")
    ap.add_argument("--reconstructor", help="the path that drives the loops (default slopes_gc, else slopes)")
    ap.add_argument("--loop-config", help="pwfs-loop --config file under every run")
    ap.add_argument("--calib")
    ap.add_argument("--runtime-so")
    ap.add_argument("--sim-so")
    ap.add_argument("--sim", default=str(ROOT / "build" / "bin" / "pwfs-sim"), help="pwfs-sim executable")
    ap.add_argument("--threads", type=int, help="pwfs-sim threads")
    ap.add_argument("--probe-steps", type=int)
    ap.add_argument("--dry-run", action="store_true")
    a = ap.parse_args(argv)
    spec = dict(DEFAULTS)
    for k, v in (("seeing_arcsec", a.seeing), ("magnitudes", a.magnitudes), ("gains", a.gains),
                 ("steps", a.steps), ("transient_steps", a.transient_steps), ("every", a.every),
                 ("seeds", a.seeds), ("reconstructor", a.reconstructor), ("threads", a.threads),
                 ("probe_steps", a.probe_steps)):
        if v is not None:
            spec[k] = v
    spec.update(loop_config=a.loop_config, calib=a.calib, runtime_so=a.runtime_so, sim_so=a.sim_so,
                sim=str(Path(a.sim).absolute()))
    try:
        return main_run(spec, Path(a.out).absolute(), a.dry_run)
    except ConfigError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
