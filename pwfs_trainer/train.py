"""Trains the CNN reconstructor on `pwfs-sim` datasets (paper: "Model Training").

    python -m pwfs_trainer.train --config demo|cpu|ship|paper|FILE.json --train DIR [DIR ...] \
        --val DIR [DIR ...] --calib DIR --out DIR [--key=value ...]   # any TrainConfig field (config.py)
    torchrun --nproc_per_node=G -m pwfs_trainer.train ...   # DDP: the global batch stays batch_size

Several --train (or --val) directories are read as one set, without copying (memory-mapped; they
must share the calibration). --fresh_noise=true trains on their noiseless frames and draws the
detector noise anew for every sample every epoch (noise.py), at a magnitude uniform in
[mag_min, mag_max]. --target=residual trains the network on truth minus the gain-scheduled slopes
linear estimate of the same noisy frame (gains.py: the gains are fitted once before training and
saved in the checkpoint); loss and validation are on base + network, the final reconstructor.


The out directory holds
  ckpt.pt   the latest state (weights, optimizer, early-stopping state, curves); running the same
            command again resumes from it, with the same result as an uninterrupted run;
  best.pt   the best-validation weights with their model arguments, config, preprocessing state and
            provenance: everything export.py and the evaluation need;
  log.json  the config, dataset and calibration hashes, the curves, the outcome.
Ctrl-C or SIGTERM (a batch system's pre-emption) finishes the current step, saves ckpt.pt and exits.
"""
import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from pwfs_formats import FormatError

from . import data, gains, noise
from .config import PRESETS, RUN_CONTROL, TrainConfig, check_config, load_config  # noqa: F401
from .model import ModelConfig, PWFSNet, count_parameters, describe, init_seeded


def seed_of(*key):
    """A 62-bit seed from integers (the run seed, a purpose, epoch, step...)."""
    return int(np.random.SeedSequence([int(k) for k in key]).generate_state(1, np.uint64)[0] >> 2)


def git_describe():
    try:
        return subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], capture_output=True,
                              text=True, cwd=os.path.dirname(os.path.abspath(__file__)),
                              timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def native_bf16(device, cpuinfo=None):
    """Whether bf16 autocast runs on hardware bf16 units: CUDA that supports it, or a CPU with AMX
    or AVX512_BF16 (flags of /proc/cpuinfo, or the text given). Elsewhere torch emulates it."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            return False
    flags = set()
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags.update(line.partition(":")[2].split())
    return bool(flags & {"amx_bf16", "avx512_bf16"})


def save_atomic(obj, path):
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def write_json_atomic(obj, path):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(tmp, path)


def epoch_batches(n, batch_size, seed, epoch):
    """The epoch's shuffled batches: a function of (seed, epoch) only, so a resumed run replays them."""
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    return [perm[i:i + batch_size] for i in range(0, n, batch_size)]


def frame_loss(pred, y, rms, cfg, flux=None):
    """Per-frame MSE over the modes (no per-mode rescaling: the large low-order coefficients weigh
    most, as in the paper), times a * b^rms, and times 1/flux^2 when given (flux: each frame's flux
    plane value, see flux_weight); the mean over the batch (Keras' sample_weight)."""
    per_frame = ((pred.float() - y) ** 2).mean(1)                   # (B,)
    if cfg.sample_weights:
        per_frame = per_frame * (cfg.weight_a * cfg.weight_b ** rms)
    if flux is not None:
        per_frame = per_frame / flux.float() ** 2
    return per_frame


def flux_of(x, cfg):
    """The flux plane's value of each input (B,) when the loss is flux-weighted, else None."""
    return x[:, -1, 0, 0] if cfg.flux_input and cfg.flux_weight else None


@torch.no_grad()
def validate(model, x_val, y_val, cfg, device, amp, base_val=None):
    """Validation MSE (nm^2, early stopping; flux-weighted as the loss under flux_weight, else
    unweighted) and mean residual RSS over the modes (nm), of base + network when there is a linear
    base."""
    model.eval()
    se, rss = 0.0, 0.0
    for i in range(0, len(x_val), cfg.eval_batch_size):
        x = torch.from_numpy(x_val[i:i + cfg.eval_batch_size]).to(device)
        if cfg.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with amp:
            pred = model(x)
        pred = pred.float()
        if base_val is not None:
            pred = pred + torch.from_numpy(base_val[i:i + cfg.eval_batch_size]).to(device)
        err = pred - torch.from_numpy(y_val[i:i + cfg.eval_batch_size]).to(device)
        fl = flux_of(x, cfg)
        se += float(((err.double() ** 2).sum(1) / (1.0 if fl is None else fl.double() ** 2)).sum())
        rss += float((err.double() ** 2).sum(1).sqrt().sum())
    model.train()
    return se / y_val.size, rss / len(y_val)


class StopFlag:
    """First SIGINT/SIGTERM: finish the step, save, exit. A second SIGINT interrupts at once."""

    def __init__(self):
        self.set = False
        self.old = {s: signal.signal(s, self) for s in (signal.SIGINT, signal.SIGTERM)}

    def __call__(self, signum, frame):
        if self.set and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.set = True
        print("\ntrain: stopping after this step (Ctrl-C again to abort)", file=sys.stderr)

    def restore(self):
        for s, h in self.old.items():
            signal.signal(s, h)


def _dirs(d):
    return [os.fspath(x) for x in d] if isinstance(d, (list, tuple)) else [os.fspath(d)]


def open_sets(dirs, calib, frames, role):
    if len(set(map(os.path.abspath, dirs))) != len(dirs):
        raise ValueError(f"a {role} directory is given twice: {' '.join(dirs)}")
    return [data.open_dataset(d, calib, frames) for d in dirs]


def training_detector(sets):
    """The one detector (noise.Detector) of the training sets' metadata; refused when they differ."""
    dets = {d.dir: noise.Detector.from_metadata(d.metadata, f"{d.dir}/metadata.json") for d in sets}
    if len(set(dets.values())) > 1:
        raise ValueError(f"training sets with different detectors or photometry: {sorted(dets)}")
    return next(iter(dets.values()))


class Inputs:
    """Raw frames (a torch batch) -> network input, in torch, for frames drawn on the fly."""

    def __init__(self, pre, device):
        self.layout, self.scale, self.flux = pre.layout, pre.scale, pre.flux_channel
        self.ref = torch.from_numpy(pre.ref).to(device)

    def __call__(self, frames):
        x = noise.to_layout(noise.reduced_intensity(frames, self.ref, self.scale), self.layout)
        if self.flux is None:
            return x
        # data.flux_value's formula in float32 (exact float32 operations, as the runtime's)
        s = torch.tensor(self.scale, dtype=torch.float32) / frames.double().sum(dim=(1, 2)).float()
        k = torch.tensor(self.flux["reference_total_adu"] / self.scale, dtype=torch.float32)
        v = torch.sqrt(s * k).clamp(max=float(np.float32(self.flux["max"])))
        return torch.cat([x, v[:, None, None, None].expand(-1, 1, *x.shape[2:])], dim=1)


def flux_reference_adu(det, calib, magnitude):
    """The expected total ADU of the calibration's flat-wavefront frame at this magnitude: the
    reference F of the flux plane (EMCCD: mean em_gain * (photons + dark) electrons per pixel)."""
    i0 = np.asarray(calib.reference_frame, np.float64)
    e = det.photons(magnitude) * i0.sum() + det.dark_e * i0.size
    return float(e * det.em_gain / det.e_per_adu)


@torch.no_grad()
def linear_estimates(sets, lin, cfg, det, device, draws):
    """(chat (N, n), truth (N, n), slopes scale (N,), map RMS (N,) nm) of the training set: the
    linear estimate of each noisy frame, or of `draws` noise draws of each noiseless one (magnitudes
    from the configured range)."""
    chat, truth, scale, rms = [], [], [], []
    mags = (cfg.gain_fit_mag,) * 2 if cfg.gain_fit_mag > 0 else (cfg.mag_min, cfg.mag_max)
    for d in range(draws):
        for i, fr in sets.chunks("frames", 256):
            f = torch.from_numpy(fr)
            if cfg.fresh_noise:
                f, _ = noise.noisy_batch(f, det, mags, seed_of(cfg.seed, 2, d, i), device)
            c, sc = lin.with_scale(f.to(device).float())
            chat.append(c.cpu().numpy())
            scale.append(sc.cpu().numpy())
            rows = np.arange(i, i + len(fr))
            truth.append(sets.rows("coeffs", rows)[:, :cfg.n_modes])
            rms.append(sets.rows("rms_nm", rows))
    return (np.concatenate(chat), np.concatenate(truth).astype(np.float32), np.concatenate(scale),
            np.concatenate(rms).astype(np.float64))


def fit_linear_base(sets, lin, cfg, det, device):
    """The checkpoint's "linear_base": the scheduled table (cfg.gain_flux_bins x cfg.gain_shape_bins x
    cfg.gain_bins bins) the residual target uses, and the per-mode table (one bin) for the
    evaluation's baselines."""
    chat, truth, scale, rms = linear_estimates(sets, lin, cfg, det, device,
                                               cfg.gain_fit_draws if cfg.fresh_noise else 1)
    w = cfg.gain_fit_decay ** rms if cfg.gain_fit_decay < 1 else None
    sched = gains.fit_gains(chat, truth, cfg.gain_bins, scale, cfg.gain_flux_bins, w,
                            cfg.gain_shape_bins, cfg.gain_shape_from)
    per_mode = gains.fit_gains(chat, truth, 1)
    res = lambda est: float(np.sqrt(((est - truth) ** 2).sum(1)).mean())  # noqa: E731
    return {"reconstructor": "slopes", "n_modes": cfg.n_modes, "scheduled": sched.state_dict(),
            "per_mode": per_mode.state_dict(), "n_fit": len(chat),
            "fit_rss_nm": {"linear": res(chat), "per_mode": res(per_mode.apply(chat)),
                           "scheduled": res(sched.apply(chat, scale))}}


@torch.no_grad()
def base_of(frames_iter, lin, table, device):
    """Gain-scheduled linear estimates of fixed frames, (N, n) float32."""
    return np.concatenate([table.apply(*lin.with_scale(torch.from_numpy(np.asarray(f, np.float32)).to(device)))
                           .cpu().numpy() for f in frames_iter])


def train(cfg, train_dir, val_dir, calib_dir, out_dir, progress=True):
    # DDP under torchrun (RANK/WORLD_SIZE/LOCAL_RANK set); a plain process is world size 1.
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if cfg.device == "auto":
        device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(cfg.device)
    if world > 1:
        import torch.distributed as dist
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    torch.set_num_threads(cfg.threads)
    main = rank == 0
    check_config(cfg)
    ckpt_path, best_path = os.path.join(out_dir, "ckpt.pt"), os.path.join(out_dir, "best.pt")
    log_path = os.path.join(out_dir, "log.json")

    # Everything is checked before out_dir is made: a refused run leaves nothing behind.
    calib = data.open_calibration(calib_dir)
    tr_sets = open_sets(_dirs(train_dir), calib, "noiseless" if cfg.fresh_noise else cfg.frames, "--train")
    va_sets = open_sets(_dirs(val_dir), calib, "noisy" if cfg.fresh_noise else cfg.frames, "--val")
    for ds in tr_sets + va_sets:
        if ds.coeffs.shape[1] < cfg.n_modes:
            raise ValueError(f"{ds.dir}: {ds.coeffs.shape[1]} modes, n_modes = {cfg.n_modes}")
    tr = data.Concat(tr_sets, cfg.max_train_frames)
    va = data.Concat(va_sets)
    n_train = len(tr)
    det = training_detector(tr_sets) if cfg.fresh_noise or cfg.flux_input else None
    lin = gains.SlopesLinear(calib.dir, cfg.n_modes, device) if cfg.target == "residual" else None
    provenance = {"train": tr.describe(), "val": va.describe(),
                  "calibration": {"dir": os.path.abspath(calib.dir), "id": calib.id,
                                  "sha256": calib.metadata_sha256},
                  "n_train_used": n_train, "code_version": git_describe(),
                  "torch_version": torch.__version__}

    ck = torch.load(ckpt_path, map_location="cpu", weights_only=False) if os.path.exists(ckpt_path) else None
    if ck is not None:
        # Resume: the run must be the same run (config, data, calibration), run control aside.
        # Keys added since the checkpoint was written take their defaults (which keep old behaviour).
        saved = dict(dataclasses.asdict(TrainConfig()), **ck["config"])
        old = {k: v for k, v in saved.items() if k not in RUN_CONTROL}
        new = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in RUN_CONTROL}
        diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        # A larger epoch bound extends a run (the plateau schedule does not depend on it); the
        # checkpoint then records the new bound and "extended_from_max_epochs" the first one.
        if diff == ["max_epochs"] and new["max_epochs"] > old["max_epochs"]:
            if main:
                print(f"train: extending {ckpt_path} from {old['max_epochs']} to {new['max_epochs']} epochs",
                      file=sys.stderr)
            provenance["extended_from_max_epochs"] = ck["provenance"].get("extended_from_max_epochs",
                                                                          old["max_epochs"])
            diff = []
        if diff:
            raise SystemExit(f"train: {ckpt_path} is a run with other settings ({', '.join(diff)}); "
                             f"use another --out")
        for part in ("train", "val", "calibration"):
            a, b = ck["provenance"][part], provenance[part]
            key = "sha256" if part == "calibration" else "metadata_sha256"
            if a[key] != b[key]:
                raise SystemExit(f"train: {ckpt_path} was trained on another {part} set; use another --out")
        mcfg = ModelConfig(**ck["model_args"])
        pre = data.Preprocess.from_state(ck["preprocess"])
        model = PWFSNet(mcfg)
        model.load_state_dict(ck["model"])
        linear_base = ck.get("linear_base")
        st = ck["state"]
        provenance["code_version_at_start"] = ck["provenance"].get("code_version_at_start",
                                                                   ck["provenance"]["code_version"])
    else:
        flux = ({"reference_total_adu": flux_reference_adu(det, calib, cfg.flux_ref_mag), "max": cfg.flux_max}
                if cfg.flux_input else None)
        pre = data.Preprocess(calib.reference_frame, cfg.layout, cfg.scaling, cfg.scale, flux_channel=flux)
        if cfg.scaling == "pixel":                       # an ablation: a copy of the set is fine
            pre.fit(np.concatenate([f for _, f in tr.chunks("frames")]))
        linear_base = fit_linear_base(tr, lin, cfg, det, device) if lin is not None else None
        if linear_base is not None and main:
            r = linear_base["fit_rss_nm"]
            shape_from = f"; shape from mode {cfg.gain_shape_from}" if cfg.gain_shape_bins > 1 else ""
            print(f"train: linear base fitted on {linear_base['n_fit']} frames, mean residual RSS "
                  f"{r['linear']:.2f} (slopes) -> {r['per_mode']:.2f} (per-mode gains) -> "
                  f"{r['scheduled']:.2f} nm ({cfg.gain_flux_bins} flux x {cfg.gain_shape_bins} shape x "
                  f"{cfg.gain_bins} RSS bins{shape_from})", file=sys.stderr)
        mask = data.mask_indices(calib.valid_pixels, calib.frame_shape, cfg.layout)
        c, h, w = data.layout_shape(calib.frame_shape, cfg.layout, cfg.flux_input)
        mcfg = ModelConfig(in_channels=c, height=h, width=w, channels=cfg.channels, depth=cfg.depth,
                           kernel=cfg.kernel, batchnorm=cfg.batchnorm, n_mask=len(mask),
                           n_modes=cfg.n_modes, layout=cfg.layout)
        model = init_seeded(mcfg, mask, cfg.seed)
        if cfg.init_from:
            from . import export
            try:
                src = cfg.init_from
                if cfg.init_prune:      # every rank prunes alike; only rank 0 keeps its copy in the run
                    import tempfile
                    from .prune import prune_model
                    src = os.path.join(out_dir if main else tempfile.mkdtemp(prefix="init-pruned-"), "init_pruned")
                    prune_model(cfg.init_from, cfg.channels, src)
                h = export.init_from_exported(model, src)
            except (ValueError, FormatError) as e:
                raise SystemExit(f"train: {e}") from None
            provenance["init_from"] = {"dir": os.path.abspath(cfg.init_from), "model_sha256": h,
                                       **({"pruned_from_sha256": export.model_hash(cfg.init_from),
                                           "channels": cfg.channels} if cfg.init_prune else {})}
        st = {"epoch": 0, "step_in_epoch": 0, "global_step": 0, "best_val_mse": float("inf"),
              "best_val_rss_nm": float("inf"), "best_epoch": -1, "bad_epochs": 0, "curves": [],
              "epoch_loss_sum": 0.0, "status": "running"}
        provenance["code_version_at_start"] = provenance["code_version"]
    os.makedirs(out_dir, exist_ok=True)

    if main:
        print(f"train: {describe(mcfg)}; {n_train} train frames in {len(tr_sets)} set(s) ({tr.frames_kind}"
              f"{f', fresh noise at magnitudes {cfg.mag_min}-{cfg.mag_max}' if cfg.fresh_noise else ''}), "
              f"{len(va)} val frames, target {cfg.target}, "
              f"device {device}, world {world}, {'resuming at step ' + str(st['global_step']) if ck else 'fresh'}",
              file=sys.stderr)
    log = {"config": dataclasses.asdict(cfg), "model_args": dataclasses.asdict(mcfg),
           "n_parameters": count_parameters(model), "provenance": provenance, "state": st}
    if st["status"] == "done" and st["epoch"] < cfg.max_epochs and st["bad_epochs"] < cfg.patience:
        st["status"] = "running"                 # a finished run whose epoch bound was raised
    if st["status"] == "done":
        if main:
            print(f"train: {out_dir} is already done (best epoch {st['best_epoch']})", file=sys.stderr)
        if world > 1:
            torch.distributed.destroy_process_group()
        return st

    st["status"], st["stop_reason"] = "running", None
    model.to(device)
    if cfg.channels_last:
        model.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if ck is not None:
        opt.load_state_dict(ck["optimizer"])       # carries the current (possibly decayed) lr
    st.setdefault("lr", cfg.lr)              # new runs, and checkpoints from before the lr cut
    st.setdefault("lr_bad_epochs", 0)
    net = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel
        net = DistributedDataParallel(model, device_ids=[local_rank] if device.type == "cuda" else None)
    use_bf16 = cfg.bf16 and native_bf16(device)
    if cfg.bf16 and not use_bf16 and main:
        print("train: bf16 autocast asked for, but this device has no bf16 units (amx_bf16, avx512_bf16): "
              "training in fp32", file=sys.stderr)
    log["bf16_autocast"] = use_bf16
    amp = torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16)
    x_val = np.concatenate([pre(f) for _, f in va.chunks("frames")])  # (Nv, C, h, w) float32, in RAM
    x_train = None
    if cfg.cache_inputs and not cfg.fresh_noise:                     # (N, C, h, w) float32, in RAM
        x_train = np.concatenate([pre(f) for _, f in tr.chunks("frames")])
    y_val = np.concatenate([c[:, :cfg.n_modes] for _, c in va.chunks("coeffs")]).astype(np.float32)
    table = gains.GainTable.from_state(linear_base["scheduled"]) if linear_base else None
    base_val = base_train = None
    if table is not None:                    # the base of fixed frames, once: (N, n_modes) float32
        base_val = base_of((f for _, f in va.chunks("frames", 256)), lin, table, device)
        if not cfg.fresh_noise:
            base_train = base_of((f for _, f in tr.chunks("frames", 256)), lin, table, device)
    inputs = Inputs(pre, device) if cfg.fresh_noise else None
    if main and st["global_step"] == 0 and table is not None:
        e = np.sqrt(((base_val - y_val).astype(np.float64) ** 2).sum(1)).mean()
        print(f"train: validation RSS of the linear base alone {e:.3f} nm", file=sys.stderr)

    def batch(b):
        """(x, y, rms, base) tensors on the device for this rank's share of global batch b."""
        if not cfg.fresh_noise:
            mine = np.sort(b[rank::world])
            x, y, rms = (torch.from_numpy(a).to(device) for a in data.load_batch(tr, mine, pre, cfg.n_modes, x_train))
            base = torch.from_numpy(base_train[mine]).to(device) if base_train is not None else None
            return x, y, rms, base
        # The whole global batch's noise is drawn on every rank (one seed per step), so the noise of
        # a frame does not depend on the number of ranks; each rank keeps its share.
        bb = np.sort(b)
        adu, _ = noise.noisy_batch(torch.from_numpy(tr.rows("frames", bb)), det, (cfg.mag_min, cfg.mag_max),
                                   seed_of(cfg.seed, 1, st["epoch"], st["step_in_epoch"]), device)
        keep = torch.from_numpy(np.searchsorted(bb, np.sort(b[rank::world]))).to(device)
        adu = adu[keep]
        idx = bb[keep.cpu().numpy()]
        y = torch.from_numpy(np.array(tr.rows("coeffs", idx)[:, :cfg.n_modes], np.float32)).to(device)
        rms = torch.from_numpy(np.array(tr.rows("rms_nm", idx), np.float32)).to(device)
        base = table.apply(*lin.with_scale(adu)) if table is not None else None
        return inputs(adu), y, rms, base

    def snapshot():
        return {"model_args": dataclasses.asdict(mcfg), "config": dataclasses.asdict(cfg),
                "preprocess": pre.state_dict(), "provenance": provenance, "linear_base": linear_base,
                "model": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}}

    def save_ckpt():
        if main:
            save_atomic(dict(snapshot(), optimizer=opt.state_dict(), state=st), ckpt_path)
            write_json_atomic(log, log_path)

    stop, t_start = StopFlag(), time.time()
    try:
        while st["epoch"] < cfg.max_epochs:
            batches = epoch_batches(n_train, cfg.batch_size, cfg.seed, st["epoch"])
            batches = [b for b in batches if len(b) >= world]
            bar = None
            if progress and main:
                from tqdm import tqdm
                bar = tqdm(total=len(batches), initial=st["step_in_epoch"], desc=f"epoch {st['epoch']}",
                           leave=False, file=sys.stderr)
            t_epoch = time.time()
            while st["step_in_epoch"] < len(batches):
                # Stop between steps only, so the saved state is always a consistent one.
                halt = stop.set or bool(cfg.max_steps and st["global_step"] >= cfg.max_steps)
                if world > 1:
                    h = torch.tensor(float(halt), device=device)
                    torch.distributed.all_reduce(h, op=torch.distributed.ReduceOp.MAX)
                    halt = bool(h.item())
                if halt:
                    st["status"], st["stop_reason"] = "stopped", "signal" if stop.set else "max_steps"
                    save_ckpt()
                    return st
                b = batches[st["step_in_epoch"]]
                x, y, rms, base = batch(b)
                if cfg.channels_last:
                    x = x.contiguous(memory_format=torch.channels_last)
                with amp:
                    pred = net(x)                                           # (b, n_modes)
                if base is not None:
                    pred = pred.float() + base                      # the reconstructor: base + network
                # Sum over this rank's share / global batch * world: DDP's gradient mean over the ranks
                # then equals the single-process gradient of the global batch mean.
                loss = frame_loss(pred, y, rms, cfg, flux_of(x, cfg)).sum() * (world / len(b))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                lv = loss.detach()
                if world > 1:                                   # the global batch's loss, for the log
                    torch.distributed.all_reduce(lv)
                lv = float(lv) / world
                st["step_in_epoch"] += 1
                st["global_step"] += 1
                st["epoch_loss_sum"] += lv
                if bar is not None:
                    bar.update(1)
                    last = st["curves"][-1] if st["curves"] else None
                    bar.set_postfix(loss=f"{lv:.4g}",
                                    val_rss_nm=f"{last['val_rss_nm']:.2f}" if last else "-")
                if cfg.ckpt_every_steps and st["global_step"] % cfg.ckpt_every_steps == 0:
                    save_ckpt()
            if bar is not None:
                bar.close()
            # Epoch end: validation, early stopping, checkpoints.
            val_mse, val_rss = validate(model, x_val, y_val, cfg, device, amp, base_val)
            row = {"epoch": st["epoch"], "steps": st["global_step"],
                   "train_loss": st["epoch_loss_sum"] / max(len(batches), 1),
                   "val_mse": val_mse, "val_rss_nm": val_rss, "lr": st["lr"], "seconds": time.time() - t_epoch}
            st["curves"].append(row)
            if main:
                print(f"epoch {row['epoch']}: loss {row['train_loss']:.4g}, val mse {val_mse:.4g} nm^2, "
                      f"val rss {val_rss:.3f} nm ({row['seconds']:.0f} s{time_left(row, st, cfg, t_start)})",
                      file=sys.stderr)
            st["epoch"] += 1
            st["step_in_epoch"], st["epoch_loss_sum"] = 0, 0.0
            if val_mse < st["best_val_mse"]:
                st.update(best_val_mse=val_mse, best_val_rss_nm=val_rss, best_epoch=row["epoch"], bad_epochs=0,
                          lr_bad_epochs=0)
                if main:
                    save_atomic(dict(snapshot(), epoch=row["epoch"], val_mse=val_mse, val_rss_nm=val_rss),
                                best_path)
            else:
                st["bad_epochs"] += 1
                st["lr_bad_epochs"] += 1
                if cfg.lr_decay < 1.0 and st["lr_bad_epochs"] >= cfg.lr_patience and st["lr"] > cfg.min_lr:
                    # A plateau at a high lr is mostly gradient noise; a smaller step finds the floor.
                    st["lr"], st["lr_bad_epochs"] = max(st["lr"] * cfg.lr_decay, cfg.min_lr), 0
                    for g in opt.param_groups:
                        g["lr"] = st["lr"]
                    if main:
                        print(f"train: lr -> {st['lr']:.3g}", file=sys.stderr)
            if st["bad_epochs"] >= cfg.patience:
                break
            if cfg.time_limit_min and time.time() - t_start > 60 * cfg.time_limit_min:
                st["status"], st["stop_reason"] = "stopped", "time_limit"
                if main:
                    print(f"train: time limit {cfg.time_limit_min} min reached; run again to continue",
                          file=sys.stderr)
                save_ckpt()
                return st
            save_ckpt()
        st["status"] = "done"
        save_ckpt()
        if main:
            print(f"train: done, best epoch {st['best_epoch']}: val rss {st['best_val_rss_nm']:.3f} nm "
                  f"-> {best_path}", file=sys.stderr)
        return st
    finally:
        stop.restore()
        if world > 1:
            torch.distributed.destroy_process_group()


def time_left(row, st, cfg, t_start):
    """", at most ~N min left" from this epoch's time and the epoch bound (and the time limit)."""
    left = row["seconds"] * (cfg.max_epochs - row["epoch"] - 1)
    if cfg.time_limit_min:
        left = min(left, max(60 * cfg.time_limit_min - (time.time() - t_start), 0.0))
    return f", at most ~{left / 60:.1f} min left"


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pwfs_trainer.train", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="demo", help=f"{', '.join(PRESETS)}, or a JSON file of TrainConfig fields")
    ap.add_argument("--train", required=True, nargs="+", help="dataset directories, read as one set")
    ap.add_argument("--val", required=True, nargs="+")
    ap.add_argument("--calib", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--no-progress", action="store_true")
    args, rest = ap.parse_known_args(argv)
    cfg = load_config(args.config, rest)
    try:
        st = train(cfg, args.train, args.val, args.calib, args.out, progress=not args.no_progress)
    except (data.CalibrationMismatch, FileNotFoundError, ValueError) as e:
        print(f"train: {e}", file=sys.stderr)
        return 2
    # A run stopped by a signal exits 130; by max_steps or the time limit it is a usable (resumable)
    # result, so 0: `make demo` goes on with best.pt.
    return 130 if st.get("stop_reason") == "signal" else 0


if __name__ == "__main__":
    sys.exit(main())
