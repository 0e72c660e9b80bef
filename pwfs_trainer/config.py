"""The training configuration: `TrainConfig` (every field a `--key=value` of `python -m
pwfs_trainer.train`), the presets and what was measured to choose them, and the checks that refuse
a configuration before anything is read or written.

`load_config` builds one from a preset name or a JSON file of fields, then the command line's
overrides. Checkpoints and logs store `dataclasses.asdict(cfg)`, so a field added here needs a
default that keeps the earlier behaviour (a resumed run fills the keys its checkpoint lacks with it).
"""
import dataclasses
import json
import math
import os
from dataclasses import dataclass


@dataclass
class TrainConfig:
    # Model (model.py). Defaults are the paper's network.
    layout: str = "full"          # "full" 1x140x140 (paper) or "quadrants" 4x70x70 (~4x cheaper convs)
    channels: int = 16            # filters per conv block (paper: 16)
    depth: int = 3                # conv blocks (paper: 3)
    kernel: int = 5               # (paper: 5x5)
    batchnorm: bool = False       # the paper does not say; off (see model.py); folded at export if on
    n_modes: int = 400            # targets: the first n_modes true KL coefficients, nm (paper: 400)
    # Data (data.py).
    frames: str = "auto"          # "noisy" frames.npy, "noiseless" frames_noiseless.npy, auto: noisy if present
    scaling: str = "fixed"        # "fixed" x scale (paper; the only one the model format exports), "frame", "pixel"
    scale: float = 1000.0         # the paper's fixed input scale
    max_train_frames: int = 0     # use only the first N training frames (0: all), for quick runs
    cache_inputs: bool = True     # preprocess the training set once into RAM (1.3 GB at the paper's
                                  # 17,100 frames): per batch it costs ~0.45 s per 256 frames on 2 cores
                                  # (not with fresh_noise: each epoch's inputs are new)
    # Fresh detector noise (noise.py): train on frames_noiseless.npy, noise drawn per sample per epoch
    # at a magnitude uniform in [mag_min, mag_max] (equal: a fixed magnitude); validation on frames.npy.
    fresh_noise: bool = False
    mag_min: float = 8.0
    mag_max: float = 8.0
    # Flux input (docs/model-format.md, input.flux_channel): the network also sees sqrt(F / total) as
    # one more input plane, F the expected total ADU of a flat-wavefront frame at flux_ref_mag, capped
    # at flux_max, so that one network trained over a magnitude range knows how noisy each frame is.
    flux_input: bool = False
    flux_ref_mag: float = 8.0
    flux_max: float = 4.0
    # Each frame's loss (and the validation MSE) times 1/v^2 = total/F, v its flux plane: the photon
    # noise variance of an estimate goes as 1/flux, so without it the faint frames' noise dominates
    # the loss and the network learns to denoise magnitude 10 instead of correcting the bright
    # frames' non-linearity (measured: after 3 epochs, magnitude 8 no better than the linear base).
    flux_weight: bool = False
    # Target (gains.py): "modes" (the true coefficients) or "residual" (truth minus the gain-scheduled
    # slopes linear estimate of the same noisy frame, gain_bins RSS bins fitted before training on the
    # training set, with gain_fit_draws noise draws of it under fresh_noise).
    target: str = "modes"
    gain_bins: int = 5
    gain_fit_draws: int = 1
    gain_fit_mag: float = 0.0     # > 0: fit the gains at this magnitude alone (0: the training range)
    gain_flux_bins: int = 1       # > 1: that many bins of the frame's flux, each with its own RSS bins
    gain_fit_decay: float = 1.0   # weight b^rms per frame in the gain fit (1: unweighted; gains.py)
    # Shape axis: > 1 bins of q = sqrt(RSS of the estimate's modes gain_shape_from.. / its RSS) within
    # each flux bin, each with its own RSS bins. Why: wavefronts of the same RSS but different spectra
    # (more or less high-order power) see different optical gains (1: no shape axis).
    gain_shape_bins: int = 1
    gain_shape_from: int = 100
    # Warm start: an exported model directory whose weights initialise the network (same
    # architecture; a flux plane the exported model lacks starts with zero taps). "": seeded init.
    init_from: str = ""
    # init_from is a wider network: start from its `channels` filters per hidden conv of largest
    # importance (prune.py), written into the run directory as init_pruned/.
    init_prune: bool = False
    # Optimisation (paper: AdamW, lr 8e-5, weight decay 1e-5, batch 256, MSE, early stopping).
    lr: float = 8e-5
    weight_decay: float = 1e-5    # decoupled, as AdamW in Keras and PyTorch: p -= lr * wd * p
    batch_size: int = 256         # global batch; DDP ranks take equal shares
    sample_weights: bool = True   # weight a * b^rms per frame (paper): low-RMS frames count more
    weight_a: float = 1000.0
    weight_b: float = 0.975       # per nm of the map RMS (rms_nm.npy)
    max_epochs: int = 500         # a bound; early stopping ends the run first
    patience: int = 10            # epochs without a better validation MSE before stopping
    lr_decay: float = 1.0         # multiply lr by this after lr_patience epochs without a better
    lr_patience: int = 3          # validation MSE (Keras' ReduceLROnPlateau); 1.0: constant (paper)
    min_lr: float = 1e-6
    seed: int = 0                 # weights and the per-epoch shuffle; resume needs nothing else
    # Speed; none of these change what is learnt beyond float rounding.
    device: str = "auto"          # "auto": CUDA when present, else CPU
    bf16: bool = False            # bf16 autocast where the device computes bf16 natively (AMX or
                                  # AVX512_BF16 CPUs, CUDA): ~1.8x faster with AMX, a little less exact;
                                  # elsewhere fp32 (emulated bf16 measured 7x slower on an AVX2 CPU)
    channels_last: bool = False   # NHWC activations: ~2x faster in fp32 on this CPU
    eval_batch_size: int = 256
    # Run control: may differ between an interrupted run and its resumption (with cache_inputs above).
    threads: int = 2              # torch CPU threads (the dev machines have 2 shared cores)
    ckpt_every_steps: int = 0     # also save mid-epoch every N steps (0: at epoch ends only)
    max_steps: int = 0            # stop (resumable) after this many steps in total; 0: no limit
    time_limit_min: float = 0.0   # stop (resumable) at the first epoch end after this; 0: no limit


RUN_CONTROL = {"threads", "ckpt_every_steps", "max_steps", "time_limit_min", "cache_inputs"}

# "paper" is the dataclass defaults (fp32, as the paper; add --bf16=true --channels_last=true for ~4x
# on this CPU). "demo" must train within ~7 minutes on 2 cores (make demo has 20 in all): quadrant
# layout, bf16 + channels-last (the fastest pair measured), and batches of 64 at a higher learning
# rate, since a few thousand frames at batch 256 give too few steps for lr 8e-5. Measured on the
# paper grid (crossover = RMS above which the CNN beats the slopes reconstructor at magnitude 8):
# 3,000 frames, ~50 epochs: 109 nm; the same with the lr cut on plateaus and 84 epochs: 108 nm (data,
# not optimisation, limits it); 17,100 frames (make reproduce-paper's size, preset cpu): 82 nm. So the demo
# trains on 6,000 frames. The epoch bound, not the time limit (a safety net), ends a normal run, so
# the result does not depend on the machine's speed.
# "ship": the shipped model (mk/ship.mk's data: noiseless frames at f-values 1.8, 2.0, 2.2 in
# chunks, given as several --train directories): the cpu preset's quadrant CNN on the residual of the
# gain-scheduled slopes reconstructor, with fresh noise at magnitudes 7.5-10.5 and the flux plane as a
# fifth input, so that one network serves magnitudes 8-10. Measured on the 2,000-frame test sets
# through the C library (docs/results.md):
# - the base's tables have a flux axis (4 flux x 8 RSS bins, fitted over the magnitude range with
#   weights 0.99^rms): the base alone goes from 28.4 / 36.7 / 53.5 nm at m8 / m9 / m10 (one m8
#   table of 5 bins) to 27.9 / 35.3 / 43.3;
# - the network starts from the magnitude-8 model (models/hybrid_quadrant, preset "ship_m8", its
#   flux-plane taps at zero) at lr 3e-4: from a seeded start the network gained 0.1 nm over that base
#   in 7 epochs (validation 33.53 -> 33.43 nm), warm-started 2.6 nm in 12 (30.96): the mixed
#   magnitudes leave the bright frames' non-linear correction too few samples to be learnt in the
#   time, and the m8 model has learnt it. 15 epochs (best at 11; the lr fell to 8e-6), ~24 min on 2
#   cores, so `make reproduce` trains the same number on any machine.
# "ship_m8": that magnitude-8 model (fresh noise at m8 alone, 5 RSS bins, seeded start).
PRESETS = {
    "paper": {"ckpt_every_steps": 20},
    "demo": {"layout": "quadrants", "batch_size": 64, "lr": 1e-3, "lr_decay": 0.3, "lr_patience": 2,
             "max_epochs": 40, "patience": 8, "bf16": True, "channels_last": True, "time_limit_min": 9.0},
    # Paper-scale data on 2 CPU cores (make reproduce-paper REPRO_CONFIG=cpu): the demo's fast settings,
    # with the lr cut on plateaus since the epochs are few and long; bound the run by time_limit_min.
    "cpu": {"layout": "quadrants", "batch_size": 64, "lr": 1e-3, "lr_decay": 0.3, "lr_patience": 2,
            "max_epochs": 200, "patience": 8, "bf16": True, "channels_last": True, "ckpt_every_steps": 100},
}
PRESETS["ship_m8"] = dict(PRESETS["cpu"], target="residual", fresh_noise=True, max_epochs=14)
PRESETS["ship"] = dict(PRESETS["cpu"], target="residual", fresh_noise=True, mag_min=7.5, mag_max=10.5,
                       flux_input=True, flux_ref_mag=8.0, flux_weight=True, gain_flux_bins=4, gain_bins=8,
                       gain_fit_decay=0.99, gain_fit_draws=2, init_from="models/hybrid_quadrant", lr=3e-4,
                       max_epochs=15)
# "ship_shape": the default model (models/hybrid_quadrant_shape): the ship recipe on a base with a
# shape axis, 4 flux x 4 shape x 8 RSS bins, q = the share of the estimate's RSS in modes 100-399
# (two estimates of one RSS with different spectra see different optical gains), warm-started from
# models/hybrid_quadrant_flux, 8 epochs (best at 6, ~2.5 min each on 2 cores). On the card's test
# sets through the C library: the base alone 26.14 / 33.90 / 42.62 nm at m8 / m9 / m10 (the flux
# base's 27.90 / 35.26 / 43.28), the reconstructor 24.43 / 32.51 / 42.19 (24.88 / 33.13 / 42.87).
PRESETS["ship_shape"] = dict(PRESETS["ship"], gain_shape_bins=4, gain_shape_from=100,
                             init_from="models/hybrid_quadrant_flux", max_epochs=8)
# "ship_c8": the fast variant (models/hybrid_quadrant_flux_c8): the ship recipe on 8 filters per conv
# block, warm-started from the default's 8 filters of largest importance (prune.py), 15 epochs. A
# third of the default's conv MACs: the library's hybrid path 140-165 us against 240-290 us on 2
# cores (bf16 build); the price, on the card's test sets through the C library: +2.1 % mean residual
# at m8 (25.40 against 24.88 nm), +1.1 % at m9, -0.3 % at m10 (docs/results.md).
PRESETS["ship_c8"] = dict(PRESETS["ship"], channels=8, init_from="models/hybrid_quadrant_flux", init_prune=True)
# "loop": for the closed loop (docs/results.md, section 3a): residual maps recorded from loops (make
# loop-data) beside open-loop maps; the base's gains fitted at magnitude 4 (nearly noiseless: the
# optical gain alone, no Wiener shrinkage, which the loop's integrator already does over frames) in
# one flux bin, and the network warm-started from the default model with fresh noise at magnitudes
# 5-7, so that it learns the non-linearity and little shrinkage. Its base beats the slopes
# reconstructor in the loop by 1.3-10 % of Strehl where the default's loses to it by up to 4 %.
PRESETS["loop"] = dict(PRESETS["ship"], mag_min=5.0, mag_max=7.0, gain_fit_mag=4.0, gain_flux_bins=1,
                       init_from="models/hybrid_quadrant_flux", lr=2e-4, max_epochs=5)


def check_config(cfg):
    """One-line ValueError for settings that cannot run."""
    if cfg.target not in ("modes", "residual"):
        raise ValueError(f"--target must be modes or residual, not {cfg.target!r}")
    if cfg.gain_bins < 1 or cfg.gain_fit_draws < 1 or cfg.gain_flux_bins < 1:
        raise ValueError(f"--gain_bins ({cfg.gain_bins}), --gain_flux_bins ({cfg.gain_flux_bins}) and "
                         f"--gain_fit_draws ({cfg.gain_fit_draws}) must be >= 1")
    if cfg.gain_shape_bins < 1:
        raise ValueError(f"--gain_shape_bins must be >= 1, not {cfg.gain_shape_bins}")
    if cfg.gain_shape_bins > 1 and not (1 <= cfg.gain_shape_from < cfg.n_modes):
        raise ValueError(f"--gain_shape_from must be in [1, n_modes-1 = {cfg.n_modes - 1}], not {cfg.gain_shape_from}")
    if not (0 < cfg.gain_fit_decay <= 1):
        raise ValueError(f"--gain_fit_decay must be in (0, 1], not {cfg.gain_fit_decay}")
    if not (-5 <= cfg.mag_min <= cfg.mag_max <= 30):
        raise ValueError(f"the magnitude range [{cfg.mag_min}, {cfg.mag_max}] must be increasing, within "
                         f"[-5, 30] (as pwfs-sim's)")
    if cfg.fresh_noise and cfg.frames == "noisy":
        raise ValueError("--fresh_noise draws its own noise from frames_noiseless.npy: not with --frames=noisy")
    if cfg.fresh_noise and cfg.scaling != "fixed":
        raise ValueError(f"--fresh_noise preprocesses in torch with the fixed scale only, not --scaling={cfg.scaling}")
    if cfg.flux_input and not (cfg.flux_max > 0 and math.isfinite(cfg.flux_max)):
        raise ValueError(f"--flux_max must be finite and > 0, not {cfg.flux_max}")
    if cfg.flux_weight and not cfg.flux_input:
        raise ValueError("--flux_weight weighs by the flux plane: it needs --flux_input=true")
    if cfg.flux_input and cfg.frames == "noiseless" and not cfg.fresh_noise:
        raise ValueError("--flux_input reads the flux of noisy frames: not with noiseless frames and no fresh noise")
    if not (cfg.gain_fit_mag == 0 or -5 <= cfg.gain_fit_mag <= 30):
        raise ValueError(f"--gain_fit_mag must be 0 (the training range) or within [-5, 30], not {cfg.gain_fit_mag}")
    if cfg.init_prune and not cfg.init_from:
        raise ValueError("--init_prune narrows the --init_from model: give --init_from=MODEL_DIR")
    if cfg.init_from and not os.path.isfile(os.path.join(cfg.init_from, "manifest.json")):
        raise ValueError(f"--init_from {cfg.init_from}: not an exported model directory (no manifest.json)")
    if cfg.frames not in ("auto", "noisy", "noiseless"):
        raise ValueError(f"--frames must be auto, noisy or noiseless, not {cfg.frames!r}")
    if cfg.gain_flux_bins > 1 and (cfg.gain_fit_mag > 0 or cfg.mag_min == cfg.mag_max or not cfg.fresh_noise):
        raise ValueError("--gain_flux_bins > 1 fits gains over a range of fluxes: it needs --fresh_noise=true, "
                         "a magnitude range (mag_min < mag_max) and --gain_fit_mag=0")
    return cfg


def load_config(name_or_path, overrides=()):
    if name_or_path in PRESETS:
        d = dict(PRESETS[name_or_path])
    else:
        with open(name_or_path) as f:
            d = json.load(f)
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    for item in overrides:
        key, _, val = item.lstrip("-").partition("=")
        key = key.replace("-", "_")
        if key not in fields:
            raise SystemExit(f"train: unknown option --{key}")
        typ = fields[key].type
        typ = typ if isinstance(typ, str) else typ.__name__
        if typ == "bool" and val.lower() not in ("1", "true", "yes", "0", "false", "no"):
            raise SystemExit(f"train: --{key}={val}: expected true or false")
        try:
            d[key] = {"bool": lambda v: v.lower() in ("1", "true", "yes"), "int": int, "float": float,
                      "str": str}[typ](val)
        except ValueError:
            raise SystemExit(f"train: --{key}={val}: not a {typ}") from None
    unknown = set(d) - set(fields)
    if unknown:
        raise SystemExit(f"train: unknown config keys {sorted(unknown)}")
    try:
        return check_config(TrainConfig(**d))
    except (ValueError, TypeError) as e:
        raise SystemExit(f"train: {e}") from None
