"""pwfs-loop-study: the closed-loop study over seeing, guide-star magnitude and reconstructor.

    python -m pwfs_loop.study --out DIR [--config STUDY.json] [--seeing 0.6,0.8] [--magnitudes 8,9]
        [--reconstructors auto|a,b] [--gains 0.2,0.3] [--scan-magnitude M] [--transient-s T]
        [--duration-s D] [--scan-duration-s D] [--seed S] [--jobs J] [--probe-steps N]
        [--loop-config FILE] [--calib DIR] [--runtime-so F] [--sim-so F] [--dry-run]

pwfs_loop/study.json holds every key with its default; --config FILE holds any subset of them; flags
override both. The loop configuration of every run is pwfs_loop/default.json <- `loop_config` (a
pwfs-loop --config file) <- `loop` (an object of the same form) <- the run's own settings (seeing,
magnitude, reconstructor, gain, steps, seed).

1. Gain scan: at `scan_magnitude`, for every seeing, reconstructor and gain, a run of
   transient_s + scan_duration_s; the best gain of a reconstructor at a seeing is the one with the
   highest long-exposure H-band Strehl among the runs that did not diverge (all runs when every one
   diverged; ties: lower residual, then lower gain).
2. Study: for every seeing, magnitude and reconstructor, a run of transient_s + duration_s at the
   reconstructor's best gain for that seeing.
Every run has one reconstructor, the seed `seed` and a flat DM at the start: every reconstructor
and gain at a condition sees the same turbulence and the same detector-noise streams (paired).
Each run writes DIR/runs/<scan|main>/seeing<s>_mag<m>/<reconstructor>_g<gain>/ (pwfs-loop's
output) and is skipped when that directory holds a summary of the same configuration and the same
library build. Before running, a short probe measures the cost per step and the expected wall time
is printed. Outputs: DIR/results.md, DIR/results.json, DIR/strehl_vs_seeing.png, DIR/gain_scan.png.
A bad study configuration or input: one line on stderr, exit status 2, nothing written."""
import os

# BLAS on one thread, as pwfs-loop (the runs' numbers then do not depend on the machine's cores)
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import multiprocessing  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor, as_completed  # noqa: E402
from pathlib import Path  # noqa: E402

from .config import ConfigError, load  # noqa: E402
from .study_config import load_study  # noqa: E402
from .study_results import fmt, results, write_if_changed, write_results  # noqa: E402

PROG = "pwfs-loop-study"
MARKER = "study.json"


# ---- the runs -------------------------------------------------------------------------------------

LATER_KEYS = {"record_residuals": None, "record_every": 1, "record_reconstructor": None}


class Run:
    """One (phase, seeing, magnitude, reconstructor, gain) closed-loop run and its directory."""

    def __init__(self, study, out: Path, phase, seeing, magnitude, rec, gain, rate_hz):
        self.phase, self.seeing, self.magnitude, self.rec, self.gain = phase, seeing, magnitude, rec, gain
        dur = study["scan_duration_s"] if phase == "scan" else study["duration_s"]
        self.transient = int(round(study["transient_s"] * rate_hz))
        self.steps = self.transient + max(1, int(round(dur * rate_hz)))
        self.rel = Path("runs") / phase / f"seeing{fmt(seeing)}_mag{fmt(magnitude)}" / f"{rec}_g{fmt(gain)}"
        self.dir = out / self.rel
        self.cfg = load(study["loop_config"], {
            "steps": self.steps, "transient_steps": self.transient, "seed": study["seed"], "threads": 1,
            "reconstructors": [rec], "atmosphere.seeing_arcsec": seeing, "wfs.magnitude": magnitude,
            "controller.gain": gain}, user=study["loop"])

    def expected_config(self) -> dict:
        """The configuration summary.json records for this run (run() sets r0 from the seeing)."""
        from .atmosphere import seeing_to_r0
        cfg = copy.deepcopy(self.cfg)
        cfg["atmosphere"]["r0_m"] = seeing_to_r0(cfg["atmosphere"]["seeing_arcsec"])
        cfg.pop("threads")
        return json.loads(json.dumps(cfg))

    def summary(self, build_hash):
        """The run's summary.json when it is complete for this configuration and library, else None."""
        f = self.dir / "summary.json"
        if not f.is_file():
            return None
        try:
            s = json.loads(f.read_text())
        except ValueError:
            return None
        cfg = dict(s.get("config", {}))
        cfg.pop("threads", None)
        # keys the loop gained later, at their defaults, leave an earlier run's configuration as it was
        for k, v in LATER_KEYS.items():
            cfg.setdefault(k, v)
        if cfg != self.expected_config() or s.get("runtime", {}).get("build_hash") != build_hash \
                or self.rec not in s.get("reconstructors", {}):
            return None
        return s


def _execute(cfg: dict, out: str) -> float:
    """One run (in this process or a worker): pwfs-loop's run(); returns its wall time in s."""
    from .run import run
    t0 = time.perf_counter()
    run(copy.deepcopy(cfg), Path(out), log=lambda m: None)
    return time.perf_counter() - t0


def _probe(base_cfg: dict, recs, steps: int, log) -> dict:
    """Cost per step: a `steps`-step run of every reconstructor together (shared atmosphere) in a
    temporary directory. Returns {"setup_s", "atmosphere_ms", "step_ms": {rec: ms}}."""
    from .run import run
    cfg = copy.deepcopy(base_cfg)
    cfg.update(steps=steps, transient_steps=0, reconstructors=list(recs), threads=1)
    tmp = Path(tempfile.mkdtemp(prefix="pwfs-loop-study-probe-"))
    try:
        t0 = time.perf_counter()
        s = run(cfg, tmp / "probe", log=lambda m: None)
        total = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    tm = s["timing"]
    return {"setup_s": max(0.0, total - tm["wall_s"]), "atmosphere_ms": tm["atmosphere_ms_mean"],
            "step_ms": {r: s["reconstructors"][r]["step_ms_mean"] for r in recs}, "steps": steps}


def _hms(sec: float) -> str:
    sec = int(round(sec))
    h, m, s = sec // 3600, sec % 3600 // 60, sec % 60
    return f"{h} h {m:02d} min" if h else f"{m} min {s:02d} s"


def best_gain(by_gain: dict) -> float:
    """{gain: reconstructor summary} -> the best gain: highest long-exposure H Strehl among the runs
    that did not diverge (all of them when every one diverged); ties: lower residual, lower gain."""
    cand = {g: r for g, r in by_gain.items() if not r["diverged"]} or by_gain

    def key(g):
        r = cand[g]
        sr, res = r["strehl_h_long"], r["residual_nm_mean"]
        return (-(sr if math.isfinite(sr) else -1.0), res if math.isfinite(res) else math.inf, g)
    return min(cand, key=key)


# ---- the driver -----------------------------------------------------------------------------------

def prepare(study, out: Path):
    """Everything checked before anything is written: the base loop configuration, the library and
    calibration, the reconstructors, DIR. Returns (base_cfg, info, recs)."""
    from .run import _check_inputs, _pick_reconstructors, check_out_dir
    from .runtime import Runtime
    base = load(study["loop_config"], {"seed": study["seed"], "threads": 1}, user=study["loop"])
    rate = base["frame_rate_hz"]
    for k in ("duration_s", "scan_duration_s"):
        if int(round(study[k] * rate)) < 1:
            raise ConfigError(f"{k} {study[k]:g} s is less than one frame at {rate:g} Hz")
    info = _check_inputs(base)
    rt = Runtime(base["runtime_so"])
    try:
        recs = _pick_reconstructors(dict(base, reconstructors=study["reconstructors"]), rt)
    finally:
        rt.close()
    if out.exists():
        if not out.is_dir() or (any(out.iterdir()) and not (out / MARKER).is_file()):
            raise ConfigError(f"--out {out} exists and is not an earlier {PROG} output (no {MARKER})")
    for s in study["seeing_arcsec"]:        # an earlier run directory that is no pwfs-loop output
        for r in recs:
            for g in study["gains"]:
                check_out_dir(Run(study, out, "scan", s, study["scan_magnitude"], r, g, rate).dir)
    return base, info, recs


def main(argv=None):
    ap = argparse.ArgumentParser(prog=PROG, description="closed-loop study: seeing x magnitude x reconstructor")
    ap.error = lambda m: (print(f"{PROG}: {m}", file=sys.stderr), sys.exit(2))
    ap.add_argument("--out", required=True, help="study directory (runs/, results.md/.json, figures)")
    ap.add_argument("--config", help="JSON study config overriding pwfs_loop/study.json")
    ap.add_argument("--seeing", help="comma-separated seeing values at 500 nm (arcsec)")
    ap.add_argument("--magnitudes", help="comma-separated guide-star magnitudes")
    ap.add_argument("--reconstructors", help="auto (as pwfs-loop), or comma-separated names")
    ap.add_argument("--gains", help="comma-separated integrator gains to scan")
    ap.add_argument("--scan-magnitude", type=float)
    ap.add_argument("--transient-s", type=float)
    ap.add_argument("--duration-s", type=float, help="loop time after the transient (s)")
    ap.add_argument("--scan-duration-s", type=float, help="loop time after the transient of a scan run (s)")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--jobs", type=int, help="runs in parallel (processes)")
    ap.add_argument("--probe-steps", type=int, help="steps of the cost probe (0: no probe, no estimate)")
    ap.add_argument("--loop-config", help="pwfs-loop --config file under every run")
    ap.add_argument("--calib", help="calibration directory (loop calib)")
    ap.add_argument("--runtime-so", help="libpwfsrec.so (loop runtime_so)")
    ap.add_argument("--sim-so", help="libpwfsloop_sim.so (loop sim_so)")
    ap.add_argument("--dry-run", action="store_true", help="check, measure and print the expected time; run nothing")
    a = ap.parse_args(argv)

    def num_list(v, key):
        try:
            return [float(x) for x in v.split(",")]
        except ValueError:
            raise ConfigError(f"--{key} must be comma-separated numbers, not {v!r}") from None

    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    out = Path(a.out)
    try:
        over = {}
        for flag, key in ((a.seeing, "seeing_arcsec"), (a.magnitudes, "magnitudes"), (a.gains, "gains")):
            if flag is not None:
                over[key] = num_list(flag, key.replace("_arcsec", "").replace("_", "-"))
        for key in ("reconstructors", "scan_magnitude", "transient_s", "duration_s", "scan_duration_s", "seed",
                    "jobs", "probe_steps", "loop_config"):
            if getattr(a, key) is not None:
                over[key] = getattr(a, key)
        loop_over = {k: getattr(a, k) for k in ("calib", "runtime_so", "sim_so") if getattr(a, k) is not None}
        if loop_over:
            over["loop"] = loop_over
        study = load_study(a.config, over)
        base, info, recs = prepare(study, out)
    except ConfigError as e:
        log(f"{PROG}: {e}")
        return 2
    rate = base["frame_rate_hz"]
    bh = info.get("build_hash")
    seeing, mags, gains = study["seeing_arcsec"], study["magnitudes"], study["gains"]
    scans = {(s, r, g): Run(study, out, "scan", s, study["scan_magnitude"], r, g, rate)
             for s in seeing for r in recs for g in gains}
    scans = {k: (v, v.summary(bh)) for k, v in scans.items()}
    pending_scan = [k for k, (run, summ) in scans.items() if summ is None]

    def main_runs(best):
        d = {}
        for s in seeing:
            for m in mags:
                for r in recs:
                    run = Run(study, out, "main", s, m, r, best[(s, r)], rate)
                    d[(s, m, r)] = (run, run.summary(bh))
        return d

    best = mains = None
    if not pending_scan:
        best = {(s, r): best_gain({g: scans[(s, r, g)][1]["reconstructors"][r] for g in gains})
                for s in seeing for r in recs}
        mains = main_runs(best)
    n_scan_steps = next(iter(scans.values()))[0].steps
    n_steps = n_scan_steps - int(round(study["scan_duration_s"] * rate)) + max(1, int(round(study["duration_s"] * rate)))
    pending_main = [k for k, (run, summ) in mains.items() if summ is None] if mains else \
        [(s, m, r) for s in seeing for m in mags for r in recs]
    n_todo = len(pending_scan) + len(pending_main)
    log(f"{PROG}: model {info.get('model_name')} (build {str(bh)[:12]}), reconstructors {', '.join(recs)}; "
        f"{len(seeing)} seeing x {len(mags)} magnitudes, {len(gains)} gains; "
        f"{len(scans)} scan runs of {n_scan_steps} steps + {len(seeing) * len(mags) * len(recs)} runs of "
        f"{n_steps} steps; to run: {len(pending_scan)} of {len(scans)} scan runs, "
        f"{'at most ' if mains is None else ''}{len(pending_main)} of {len(seeing) * len(mags) * len(recs)} runs"
        f"{' (their gains come from the scan)' if mains is None else ''}")
    if n_todo and study["probe_steps"]:
        try:
            cost = _probe(base | {"atmosphere": {**base["atmosphere"], "seeing_arcsec": seeing[len(seeing) // 2]},
                                  "wfs": {**base["wfs"], "magnitude": study["scan_magnitude"]}},
                          recs, study["probe_steps"], log)
        except ConfigError as e:
            log(f"{PROG}: {e}")
            return 2
        per = {r: cost["atmosphere_ms"] + cost["step_ms"][r] for r in recs}
        total = sum(cost["setup_s"] + scans[k][0].steps * per[k[1]] / 1e3 for k in pending_scan) + \
            sum(cost["setup_s"] + n_steps * per[k[2]] / 1e3 for k in pending_main)
        log(f"{PROG}: cost per step ({cost['steps']}-step probe): " +
            ", ".join(f"{r} {per[r]:.0f} ms" for r in recs) +
            f" (atmosphere {cost['atmosphere_ms']:.0f} ms of it), {cost['setup_s']:.1f} s per run to start")
        log(f"{PROG}: expected wall time {_hms(total / study['jobs'])} for {n_todo} runs on {study['jobs']} "
            f"job(s) (a loop that diverges stops early: less)")
    if a.dry_run:
        return 0

    out.mkdir(parents=True, exist_ok=True)
    write_if_changed(out / MARKER, json.dumps(study, indent=2) + "\n")
    for p in list(out.glob("runs/*/*/.*.tmp-*")) + list(out.glob("runs/*/*/*.old-*")):
        shutil.rmtree(p, ignore_errors=True)     # left by a run that was killed
    done = [0]

    def execute(todo: dict, what: str):
        if not todo:
            return
        t0 = time.perf_counter()
        i = [0]

        def report(run, wall):
            done[0] += 1
            i[0] += 1
            s = run.summary(bh)
            r = s["reconstructors"][run.rec]
            log(f"  [{what} {i[0]}/{len(todo)}] seeing {fmt(run.seeing)} mag {fmt(run.magnitude)} {run.rec} "
                f"gain {fmt(run.gain)}: H Strehl {r['strehl_h_long']:.3f}, {r['residual_nm_mean']:.1f} nm"
                f"{', DIVERGED' if r['diverged'] else ''} ({wall:.0f} s, {time.perf_counter() - t0:.0f} s in)")
            return s
        if study["jobs"] == 1:
            for k, run in todo.items():
                todo[k] = (run, report(run, _execute(run.cfg, str(run.dir))))
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=study["jobs"], mp_context=ctx) as pool:
                futs = {pool.submit(_execute, run.cfg, str(run.dir)): k for k, run in todo.items()}
                for f in as_completed(futs):
                    k = futs[f]
                    todo[k] = (todo[k], report(todo[k], f.result()))
        return todo

    try:
        if pending_scan:
            ran = execute({k: scans[k][0] for k in pending_scan}, "scan")
            scans.update(ran)
            best = {(s, r): best_gain({g: scans[(s, r, g)][1]["reconstructors"][r] for g in gains})
                    for s in seeing for r in recs}
            mains = main_runs(best)
        todo = {k: run for k, (run, summ) in mains.items() if summ is None}
        if todo:
            mains.update(execute(todo, "run"))
    except ConfigError as e:
        log(f"{PROG}: {e}")
        return 2
    write_results(results(study, recs, scans, mains, best, info, base, n_steps, n_scan_steps), out)
    log(f"{PROG}: {out / 'results.md'} ({done[0]} runs made, {len(scans) + len(mains) - done[0]} complete before)")
    print((out / "results.md").read_text(), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
