"""The evaluation's command line: a model against the linear reconstructors on test sets, as the paper does.

    python -m pwfs_evaluation --model MODEL_DIR [--run RUN_DIR] --calib CALIB --test DIR [--test DIR ...]
        [--compare LABEL=RUN_DIR ...] [--train DIR --val DIR] [--out build/report] [--no-c] [--no-ridge]
    make evaluate                     # the demo's model, run and test sets -> build/report/

Metrics. x axis: RSS of the true coefficients (rss_nm.npy, all 1603 modes: the modal RMS without the
fitting error). Residual: RSS over the first n_modes (400; the model's) of (estimate - truth), nm.
Curves: moving averages over 21 consecutive frames in x, with +/- 1 standard deviation of the window.

Reconstructors, per test set (a `pwfs-sim dataset` directory; a directory of test_m{mag}_p{fvalue}
datasets is searched for them):
  cnn_torch   the run's best.pt in PyTorch, float32 (checked to export to MODEL_DIR byte for byte);
              without --run, a torch network built from MODEL_DIR's tensors;
  cnn_c       `pwfs-reconstruct --path cnn` (the C library users ship; checked to be built from
              MODEL_DIR and CALIB by the identity it prints, `pwfs-reconstruct --info`);
              `--path hybrid` (base + network) for a network trained on the residual of its base;
  linear      the simulator's slopes reconstructor (linear_slopes.npy): the paper's baseline;
  gain_mode   the slopes reconstructor (gains.py, torch, from the test frames) times per-mode gains;
  gain_sched  the same with gains scheduled in RSS bins of the estimate: the model's own linear_base
              when it has one (a residual network), else both tables fitted on the run's training
              sets' linear_slopes.npy (gains.py: least squares of the truth on the estimate);
  sched_c     `--path slopes_gc`: the scheduled base in the C library (models with a linear_base);
  slopes_c    `--path slopes`: the same reconstructor in the C library (a consistency number);
  frame       `--path frame`: the full-frame linear reconstructor (NumPy float64 without the C library);
  ridge       pwfs_trainer/ridge.py, fitted on the run's training set (its validation set picks lambda);
  cnn:LABEL   each --compare run in PyTorch (other magnitudes, f-values, the sample-weight ablation).
"cnn" in the report is cnn_c when the C library ran, else cnn_torch. The two must agree to < 0.01 nm on
every frame (a reduced-precision build, the library's default, is held to PyTorch with its own
roundings, within 0.01 nm + 2^-11 of the frame's RSS); the report says loudly when they do not, and
the exit status is then 1.
Output: OUT/report.md, OUT/metrics.json, OUT/*.png, written beside OUT and renamed into place.
Bad input (missing model, run or dataset; a dataset or C build of another calibration or model):
one line on stderr, exit status 2, OUT untouched.
"""
import argparse
import os
import sys

from .records import InputError, log, tolerance_text
from .report import fmt_f, fmt_g, fmt_ms
from .run import run


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pwfs_evaluation", description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, help="exported model directory (manifest.json)")
    ap.add_argument("--run", default=None, help="its training run (best.pt, log.json); without it the CNN "
                                               "is built from the model's tensors")
    ap.add_argument("--calib", required=True)
    ap.add_argument("--test", action="append", required=True,
                    help="a test dataset, or a directory of test_m{mag}_p{fvalue} datasets (repeatable)")
    ap.add_argument("--compare", action="append", default=[], metavar="LABEL=RUN_DIR",
                    help="another training run, evaluated in PyTorch (repeatable): other magnitudes, "
                         "f-values (robustness figure), sample weights off (ablation figure)")
    ap.add_argument("--train", default=None, help="ridge training set (default: the run's)")
    ap.add_argument("--val", default=None, help="ridge validation set (default: the run's)")
    ap.add_argument("--out", default="build/report")
    ap.add_argument("--cli", default="build/bin/pwfs-reconstruct")
    ap.add_argument("--c-header", default=None, help="a generated pwfsnet.h whose hashes the CLI's "
                                                     "--info must match (default: not checked)")
    ap.add_argument("--no-c", action="store_true", help="skip the C library (PyTorch numbers only)")
    ap.add_argument("--c-threads", type=int, default=2)
    ap.add_argument("--no-ridge", action="store_true")
    ap.add_argument("--ridge-cache", default=None, help="default: RUN/ridge_n{n_modes}.npz")
    ap.add_argument("--cache", default="build/eval-cache", help="outputs of torch and C per (model, dataset)")
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--max-frames", type=int, default=0, help="first N frames of each test set (0: all)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--device", default="auto")
    args = ap.parse_args(argv)
    try:
        M = run(args)
    except InputError as e:
        print(f"evaluate: {e}", file=sys.stderr)
        return 2
    h = M.headline
    log(f"report -> {os.path.join(args.out, 'report.md')}")
    print(f"evaluate: magnitude {h['magnitude']}, x in [145, 155] nm (n = {h['n']}): linear "
          f"{fmt_ms(h['linear_nm'])}, CNN {fmt_ms(h['cnn_nm'])}, ridge {fmt_ms(h['ridge_nm'])} nm "
          f"(paper 71 +/- 9 vs 44 +/- 11); crossover "
          f"{', '.join(f'm{k} {fmt_f(v, 0)}' for k, v in M.crossover_nm.items() if v is not None) or 'n/a'} nm "
          f"(paper 75/85/120); c_vs_torch {fmt_g(M.c_vs_torch_max_nm)} nm; CNN / scheduled gains at 150 nm "
          f"{fmt_f(h.get('ratio_cnn_over_gain_sched'), 3)}, / per-mode gains {fmt_f(h.get('ratio_cnn_over_gain_mode'), 3)}",
          file=sys.stderr)
    print(f"evaluate: report in {os.path.join(args.out, 'report.md')}")
    if M.c_vs_torch_ok is False:
        print(f"evaluate: C LIBRARY AND PYTORCH DISAGREE by {fmt_g(M.c_vs_torch_max_nm)} nm "
              f"(tolerance {tolerance_text(M.c_vs_torch_tolerance_rel)})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
