"""pwfs-loop --out DIR [--config FILE] [--seeing ARCSEC] [--magnitude M] [--steps N]
             [--reconstructors a,b,...|auto] [--seed S] [--threads T] [--gain G]
             [--calib DIR] [--runtime-so F] [--sim-so F]
             [--record-residuals FILE.npy] [--record-every K] [--record-reconstructor NAME]

Runs the closed loop (pwfs_loop/README.md). Flags override the config file, which overrides
pwfs_loop/default.json. A bad configuration or input: one line on stderr, exit status 2, nothing written."""
import os

# BLAS on one thread: the DM's matrix products then give the same bits whatever --threads is.
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        print(f"pwfs-loop: {message}", file=sys.stderr)
        sys.exit(2)


def main(argv=None):
    ap = _Parser(prog="pwfs-loop", description="closed-loop AO harness: sim_ref PWFS + libpwfsrec reconstructors")
    ap.add_argument("--out", required=True, help="output directory (summary.json, per-step .npy, plots)")
    ap.add_argument("--config", help="JSON file overriding pwfs_loop/default.json")
    ap.add_argument("--seeing", type=float, help="seeing at 500 nm, arcsec (sets r0 = 0.98 lambda / seeing)")
    ap.add_argument("--magnitude", type=float, help="guide star magnitude")
    ap.add_argument("--steps", type=int, help="loop steps (frames)")
    ap.add_argument("--reconstructors",
                    help="comma-separated: slopes, slopes_gc, hybrid, hybrid_gated, cnn, frame; or auto")
    ap.add_argument("--seed", type=int, help="seed of the atmosphere and the detector noise")
    ap.add_argument("--threads", type=int, help="reconstructor loops run in parallel on this many threads")
    ap.add_argument("--gain", type=float, help="integrator gain (controller.gain)")
    ap.add_argument("--calib", help="calibration directory (calib)")
    ap.add_argument("--runtime-so", help="libpwfsrec.so of the model (runtime_so)")
    ap.add_argument("--sim-so", help="libpwfsloop_sim.so (sim_so)")
    ap.add_argument("--record-residuals", help="write the residual OPD maps (float32 [n, P, P], nm) the WFS "
                    "sees every K steps after the transient to this .npy (record_residuals)")
    ap.add_argument("--record-every", type=int, help="K (record_every)")
    ap.add_argument("--record-reconstructor", help="whose loop is recorded (record_reconstructor; "
                    "default: the first one run)")
    a = ap.parse_args(argv)
    from .config import ConfigError, load
    from .run import run
    over = {}
    if a.seeing is not None:
        over["atmosphere.seeing_arcsec"] = a.seeing
    if a.magnitude is not None:
        over["wfs.magnitude"] = a.magnitude
    if a.steps is not None:
        over["steps"] = a.steps
    if a.reconstructors is not None:
        over["reconstructors"] = a.reconstructors if a.reconstructors == "auto" else a.reconstructors.split(",")
    if a.seed is not None:
        over["seed"] = a.seed
    if a.threads is not None:
        over["threads"] = a.threads
    for flag, key in ((a.gain, "controller.gain"), (a.calib, "calib"), (a.runtime_so, "runtime_so"),
                      (a.sim_so, "sim_so"), (a.record_residuals, "record_residuals"),
                      (a.record_every, "record_every"), (a.record_reconstructor, "record_reconstructor")):
        if flag is not None:
            over[key] = flag
    try:
        cfg = load(a.config, over)
        s = run(cfg, a.out, log=lambda m: print(m, file=sys.stderr))
    except ConfigError as e:
        print(f"pwfs-loop: {e}", file=sys.stderr)
        return 2
    for name, r in s["reconstructors"].items():
        print(f"{name}: residual {r['residual_nm_mean']:.1f} nm, H Strehl long {r['strehl_h_long']:.3f}, "
              f"latency p50 {r['latency_us_p50']:.0f} us, errors {r['error_frames']}, "
              f"{'DIVERGED' if r['diverged'] else 'stable'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
