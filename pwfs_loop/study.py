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

from .config import LINEAR, NEURAL, ROOT, ConfigError, load, read_json_object  # noqa: E402

PROG = "pwfs-loop-study"
STUDY_FILE = Path(__file__).resolve().parent / "study.json"
MARKER = "study.json"


# ---- the study configuration ----------------------------------------------------------------------

def _numlist(lo, hi, lo_open=False):
    def check(key, v):
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            v = [v]
        if not isinstance(v, list) or not v:
            raise ConfigError(f"{key} must be a non-empty list of numbers, not {v!r}")
        out = []
        for x in v:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ConfigError(f"{key} must hold finite numbers, not {x!r}")
            if (x <= lo if lo_open else x < lo) or x > hi:
                raise ConfigError(f"{key}: {x!r} is outside {'(' if lo_open else '['}{lo}, {hi}]")
            out.append(float(x))
        if len(set(out)) != len(out):
            raise ConfigError(f"{key} holds a value twice: {v!r}")
        return sorted(out)
    return check


def _num(lo, hi, integer=False, lo_open=False):
    def check(key, v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or (integer and not float(v).is_integer()):
            raise ConfigError(f"{key} must be {'an integer' if integer else 'a finite number'}, not {v!r}")
        if (v <= lo if lo_open else v < lo) or v > hi:
            raise ConfigError(f"{key}: {v!r} is outside {'(' if lo_open else '['}{lo}, {hi}]")
        return int(v) if integer else float(v)
    return check


def _recs(key, v):
    if v == "auto":
        return v
    if isinstance(v, str):
        v = [s.strip() for s in v.split(",")]
    if not isinstance(v, list) or not v or not all(isinstance(s, str) and s for s in v):
        raise ConfigError(f"{key} must be \"auto\" or a non-empty list of reconstructor names, not {v!r}")
    for s in v:
        if s not in LINEAR + NEURAL:
            raise ConfigError(f"{key}: unknown reconstructor {s!r} (known: {', '.join(LINEAR + NEURAL)})")
    if len(set(v)) != len(v):
        raise ConfigError(f"{key} names a reconstructor twice: {v!r}")
    return v


def _opt_path(key, v):
    if v is not None and (not isinstance(v, str) or not v):
        raise ConfigError(f"{key} must be null or a file name, not {v!r}")
    return v


def _obj(key, v):
    if not isinstance(v, dict):
        raise ConfigError(f"{key} must be an object (a pwfs-loop configuration), not {v!r}")
    return v


SCHEMA = {
    "loop_config": _opt_path,
    "loop": _obj,
    "seeing_arcsec": _numlist(0.05, 10),
    "magnitudes": _numlist(-10, 30),
    "reconstructors": _recs,
    "gains": _numlist(0, 2, lo_open=True),
    "scan_magnitude": _num(-10, 30),
    "transient_s": _num(0, 1e4),
    "duration_s": _num(0, 1e4, lo_open=True),
    "scan_duration_s": _num(0, 1e4, lo_open=True),
    "seed": _num(0, 2 ** 63 - 1, integer=True),
    "jobs": _num(1, 64, integer=True),
    "probe_steps": _num(0, 10_000, integer=True),
}


def load_study(config_file=None, overrides=None) -> dict:
    """study.json <- config file <- overrides -> the checked study (ConfigError on any problem)."""
    st = json.loads(STUDY_FILE.read_text())
    layers = [read_json_object(config_file, "study config")] if config_file is not None else []
    layers.append(overrides or {})
    for layer in layers:
        for k, v in layer.items():
            if k not in SCHEMA:
                raise ConfigError(f"study config: unknown key {k!r} (known: {', '.join(SCHEMA)})")
            if k == "loop" and isinstance(v, dict) and isinstance(st["loop"], dict):
                st["loop"] = _deep_merge(st["loop"], v)
            else:
                st[k] = v
    for k, check in SCHEMA.items():
        st[k] = check(k, st[k])
    if st["loop_config"] is not None:
        p = Path(st["loop_config"])
        st["loop_config"] = str(p if p.is_absolute() else ROOT / p)
    return st


def _deep_merge(a: dict, b: dict) -> dict:
    out = copy.deepcopy(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# ---- the runs -------------------------------------------------------------------------------------

def _fmt(x: float) -> str:
    return f"{x:g}"


LATER_KEYS = {"record_residuals": None, "record_every": 1, "record_reconstructor": None}


class Run:
    """One (phase, seeing, magnitude, reconstructor, gain) closed-loop run and its directory."""

    def __init__(self, study, out: Path, phase, seeing, magnitude, rec, gain, rate_hz):
        self.phase, self.seeing, self.magnitude, self.rec, self.gain = phase, seeing, magnitude, rec, gain
        dur = study["scan_duration_s"] if phase == "scan" else study["duration_s"]
        self.transient = int(round(study["transient_s"] * rate_hz))
        self.steps = self.transient + max(1, int(round(dur * rate_hz)))
        self.rel = Path("runs") / phase / f"seeing{_fmt(seeing)}_mag{_fmt(magnitude)}" / f"{rec}_g{_fmt(gain)}"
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


# ---- results --------------------------------------------------------------------------------------

def _rec_row(r: dict, gain: float, rel: Path) -> dict:
    return {"gain": gain, "strehl_h_long": r["strehl_h_long"], "strehl_h_mean": r["strehl_h_mean"],
            "residual_nm_mean": r["residual_nm_mean"], "residual_nm_std": r["residual_nm_std"],
            "diverged": r["diverged"], "diverged_at_step": r["diverged_at_step"],
            "error_frames": r["error_frames"], "run": str(rel)}


def compare(rows: dict, linear, neural) -> dict:
    """Per neural reconstructor: its Strehl against the better linear one's, and the linear loops
    that diverged where it did not."""
    out = {}
    lin = [n for n in linear if n in rows]
    if not lin:
        return out
    best = max(lin, key=lambda n: (rows[n]["strehl_h_long"] if math.isfinite(rows[n]["strehl_h_long"]) else -1.0))
    for n in neural:
        if n not in rows:
            continue
        sn, sl = rows[n]["strehl_h_long"], rows[best]["strehl_h_long"]
        out[n] = {"better_linear": best, "strehl_h_long": sn, "linear_strehl_h_long": sl,
                  "strehl_ratio": sn / sl if sl > 0 else None, "neural_ge_linear": bool(sn >= sl),
                  "linear_diverged_neural_stable": [l for l in lin if rows[l]["diverged"] and not rows[n]["diverged"]]}
    return out


def _markdown(res: dict) -> str:
    st, recs = res["study"], res["reconstructors"]
    L = ["# Closed-loop study", ""]
    L.append(f"Model `{res['model']}` (build hash `{(res['build_hash'] or '')[:16]}`), calibration "
             f"`{res['calibration']}`. Seeing at 500 nm; H-band (1650 nm) long-exposure Strehl over the "
             f"steps after the transient; every run from a flat DM with seed {st['seed']} (the same "
             f"turbulence and detector-noise streams for every reconstructor and gain: paired).")
    L.append(f"Runs: {res['steps']} steps ({res['transient_steps']} of transient) at "
             f"{res['frame_rate_hz']:g} Hz; gains scanned at magnitude {_fmt(st['scan_magnitude'])} over "
             f"{', '.join(map(_fmt, st['gains']))} with {res['scan_steps']}-step runs.")
    L += ["", f"## Best integrator gains (scan at magnitude {_fmt(st['scan_magnitude'])})", "",
          "| seeing (\") | " + " | ".join(recs) + " |", "|---" * (len(recs) + 1) + "|"]
    for s in st["seeing_arcsec"]:
        k = _fmt(s)
        L.append(f"| {k} | " + " | ".join(_fmt(res["best_gains"][k][r]) for r in recs) + " |")
    L += ["", "## Results", "",
          "| seeing (\") | magnitude | open loop (nm) | reconstructor | gain | H Strehl (long) | residual (nm) | diverged |",
          "|---|---|---|---|---|---|---|---|"]
    for c in res["conditions"]:
        for r in recs:
            x = c["reconstructors"][r]
            div = f"yes (step {x['diverged_at_step']})" if x["diverged"] else "no"
            L.append(f"| {_fmt(c['seeing_arcsec'])} | {_fmt(c['magnitude'])} | {c['open_loop_nm']:.0f} | {r} | "
                     f"{_fmt(x['gain'])} | {x['strehl_h_long']:.3f} | {x['residual_nm_mean']:.1f} | {div} |")
    neural = [n for n in recs if n in NEURAL]
    L += ["", "## Neural against the better linear reconstructor", ""]
    if not neural or not [n for n in recs if n in LINEAR]:
        L.append("Not applicable: the study has no neural or no linear reconstructor.")
    else:
        L += ["| seeing (\") | magnitude | neural | H Strehl | better linear | H Strehl | ratio | neural >= linear | "
              "linear diverged, neural stable |", "|---|---|---|---|---|---|---|---|---|"]
        for c in res["conditions"]:
            for n, v in c["neural_vs_linear"].items():
                ratio = f"{v['strehl_ratio']:.3f}" if v["strehl_ratio"] is not None else "n/a"
                L.append(f"| {_fmt(c['seeing_arcsec'])} | {_fmt(c['magnitude'])} | {n} | {v['strehl_h_long']:.3f} | "
                         f"{v['better_linear']} | {v['linear_strehl_h_long']:.3f} | {ratio} | "
                         f"{'yes' if v['neural_ge_linear'] else 'no'} | "
                         f"{', '.join(v['linear_diverged_neural_stable']) or '-'} |")
        ge = sum(v["neural_ge_linear"] for c in res["conditions"] for v in c["neural_vs_linear"].values())
        tot = sum(len(c["neural_vs_linear"]) for c in res["conditions"])
        L += ["", f"Neural >= better linear in {ge} of {tot} (condition, neural reconstructor) pairs."]
        saves = [(c, n, v) for c in res["conditions"] for n, v in c["neural_vs_linear"].items()
                 if v["linear_diverged_neural_stable"]]
        for c, n, v in saves:
            L.append(f"- seeing {_fmt(c['seeing_arcsec'])}\", magnitude {_fmt(c['magnitude'])}: "
                     f"{', '.join(v['linear_diverged_neural_stable'])} diverged, {n} did not.")
        if not saves:
            L.append("No condition where a linear loop diverged and a neural one did not.")
    L += ["", "Figures: `strehl_vs_seeing.png`, `gain_scan.png`.", ""]
    return "\n".join(L)


def _figures(res: dict, out: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    st, recs = res["study"], res["reconstructors"]
    mags = st["magnitudes"]
    fig, axes = plt.subplots(1, len(mags), figsize=(4.2 * len(mags) + 0.6, 4), sharey=True, squeeze=False)
    for ax, m in zip(axes[0], mags):
        conds = [c for c in res["conditions"] if c["magnitude"] == m]
        xs = [c["seeing_arcsec"] for c in conds]
        for i, r in enumerate(recs):
            ys = [c["reconstructors"][r]["strehl_h_long"] for c in conds]
            ln, = ax.plot(xs, ys, "o-", color=f"C{i}", label=r)
            dv = [(x, y) for x, y, c in zip(xs, ys, conds) if c["reconstructors"][r]["diverged"]]
            if dv:
                ax.plot(*zip(*dv), "x", color=ln.get_color(), ms=11, mew=2)
        ax.set_title(f"magnitude {_fmt(m)}")
        ax.set_xlabel("seeing at 500 nm (arcsec)")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("H-band Strehl (long exposure)")
    axes[0][-1].legend(fontsize=8, title="x: diverged", title_fontsize=8)
    fig.suptitle(f"model {res['model']}: best gain per reconstructor and seeing", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "strehl_vs_seeing.png", dpi=110)
    plt.close(fig)
    seeing = st["seeing_arcsec"]
    fig, axes = plt.subplots(1, len(seeing), figsize=(3.4 * len(seeing) + 0.6, 3.6), sharey=True, squeeze=False)
    for ax, s in zip(axes[0], seeing):
        for i, r in enumerate(recs):
            sc = res["scan"][_fmt(s)][r]
            gs = sorted(sc, key=float)
            ax.plot([float(g) for g in gs], [sc[g]["strehl_h_long"] for g in gs], "o-", color=f"C{i}", label=r)
            dv = [(float(g), sc[g]["strehl_h_long"]) for g in gs if sc[g]["diverged"]]
            if dv:
                ax.plot(*zip(*dv), "x", color=f"C{i}", ms=11, mew=2)
        ax.set_title(f"seeing {_fmt(s)}\"")
        ax.set_xlabel("integrator gain")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(f"H Strehl (long), magnitude {_fmt(st['scan_magnitude'])}")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "gain_scan.png", dpi=110)
    plt.close(fig)


def results(study, recs, scans, mains, best, info, base_cfg, n_steps, n_scan_steps) -> dict:
    conditions = []
    for s in study["seeing_arcsec"]:
        for m in study["magnitudes"]:
            rows, ol = {}, None
            for r in recs:
                run, summ = mains[(s, m, r)]
                rows[r] = _rec_row(summ["reconstructors"][r], run.gain, run.rel)
                ol = summ["open_loop_nm_mean"]
            conditions.append({"seeing_arcsec": s, "magnitude": m, "open_loop_nm": ol, "reconstructors": rows,
                               "neural_vs_linear": compare(rows, [r for r in recs if r in LINEAR],
                                                           [r for r in recs if r in NEURAL])})
    scan = {_fmt(s): {r: {_fmt(g): _rec_row(scans[(s, r, g)][1]["reconstructors"][r], g, scans[(s, r, g)][0].rel)
                          for g in study["gains"]} for r in recs} for s in study["seeing_arcsec"]}
    kept = {k: v for k, v in study.items() if k not in ("jobs", "probe_steps")}   # no effect on the numbers
    return {"study": kept, "reconstructors": list(recs), "linear": [r for r in recs if r in LINEAR],
            "neural": [r for r in recs if r in NEURAL], "model": info.get("model_name"),
            "build_hash": info.get("build_hash"), "calibration": base_cfg["calib"], "runtime_so": base_cfg["runtime_so"],
            "frame_rate_hz": base_cfg["frame_rate_hz"], "steps": n_steps,
            "transient_steps": next(iter(mains.values()))[0].cfg["transient_steps"], "scan_steps": n_scan_steps,
            "best_gains": {_fmt(s): {r: best[(s, r)] for r in recs} for s in study["seeing_arcsec"]},
            "conditions": conditions, "scan": scan}


def _write_if_changed(path: Path, text: str) -> bool:
    if path.is_file() and path.read_text() == text:
        return False
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
    return True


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
    _write_if_changed(out / MARKER, json.dumps(study, indent=2) + "\n")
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
            log(f"  [{what} {i[0]}/{len(todo)}] seeing {_fmt(run.seeing)} mag {_fmt(run.magnitude)} {run.rec} "
                f"gain {_fmt(run.gain)}: H Strehl {r['strehl_h_long']:.3f}, {r['residual_nm_mean']:.1f} nm"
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
    res = results(study, recs, scans, mains, best, info, base, n_steps, n_scan_steps)
    text = json.dumps(res, indent=2, allow_nan=True) + "\n"
    if _write_if_changed(out / "results.json", text) or not (out / "strehl_vs_seeing.png").is_file():
        _write_if_changed(out / "results.md", _markdown(res))
        _figures(res, out)
    log(f"{PROG}: {out / 'results.md'} ({done[0]} runs made, {len(scans) + len(mains) - done[0]} complete before)")
    print((out / "results.md").read_text(), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
