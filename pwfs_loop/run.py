"""One closed-loop run: check everything, run every reconstructor's loop on the same atmosphere,
write DIR (summary.json, per-step arrays, plots) through a temporary directory renamed at the end."""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from .atmosphere import Atmosphere, r0_to_seeing, seeing_to_r0
from .closed_loop import ClosedLoop, Optics
from .config import ConfigError
from .runtime import Runtime, calibration_sha256, load_info
from .wfs import Wfs

SUMMARY = "summary.json"


def _check_inputs(cfg) -> dict:
    """Files, the model against the calibration, the reconstructors: ConfigError on any problem."""
    calib = Path(cfg["calib"])
    for f in ("metadata.json", "pupil.npy", "kl_modes.npy", "reference_frame.npy", "reconstructor_slopes.npy"):
        if not (calib / f).is_file():
            raise ConfigError(f"calibration {calib}: {f} is missing")
    for k in ("runtime_so", "sim_so"):
        if not Path(cfg[k]).is_file():
            raise ConfigError(f"{k} {cfg[k]} is missing (build it: make loop)")
    try:
        info = load_info(cfg["runtime_so"])
    except (OSError, ValueError) as e:
        raise ConfigError(str(e)) from None
    want = info.get("calibration_sha256")
    if want is None:
        raise ConfigError(f"{cfg['runtime_so']}: the model was generated without a calibration")
    have = calibration_sha256(calib)
    if have != want:
        raise ConfigError(f"the model in {cfg['runtime_so']} was built for another calibration "
                          f"(sha256 {want[:16]}), not {calib} (sha256 {have[:16]})")
    return info


def _pick_reconstructors(cfg, rt: Runtime) -> list[str]:
    """"auto": slopes, slopes_gc when the model has it, hybrid when it has it, else cnn (a residual
    model's cnn path returns the network's correction alone, no estimate of the modes), then
    hybrid_gated when it has it."""
    want = cfg["reconstructors"]
    if want == "auto":
        want = ["slopes"] + (["slopes_gc"] if "slopes_gc" in rt.paths else []) + \
               (["hybrid"] if "hybrid" in rt.paths else ["cnn"] if "cnn" in rt.paths else []) + \
               (["hybrid_gated"] if "hybrid_gated" in rt.paths else [])
    for name in want:
        if name not in rt.paths:
            raise ConfigError(f"reconstructor {name!r}: the model in {cfg['runtime_so']} has no such path "
                              f"(it has {', '.join(sorted(rt.paths))})")
    return list(want)


def _record_plan(cfg, names, out: Path):
    """(reconstructor, steps) of the residual recording, or None: every K steps from the transient."""
    if cfg["record_residuals"] is None:
        return None
    name = cfg["record_reconstructor"] or names[0]
    if name not in names:
        raise ConfigError(f"record_reconstructor {name!r} is not among the reconstructors run "
                          f"({', '.join(names)})")
    if out in Path(cfg["record_residuals"]).parents:
        raise ConfigError(f"record_residuals {cfg['record_residuals']} lies inside --out {out}, which is replaced whole")
    t, every = cfg["transient_steps"], cfg["record_every"]
    n = (cfg["steps"] - t) // every
    return name, [t + i * every for i in range(n)]


def _save_npy_tmp(final: Path, arr) -> Path:
    """arr into a temporary file beside final (renamed onto it once everything else is written)."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}.npy")
    np.save(tmp, arr)
    return tmp


def _write_outputs(tmp: Path, cfg, loops, atm_rms, summary):
    for lp in loops:
        for k in ("residual_nm", "strehl_h", "latency_us", "status", "saturated", "dm_rms_nm"):
            np.save(tmp / f"{lp.name}_{k}.npy", getattr(lp, k)[: cfg["steps"]])
    np.save(tmp / "open_loop_nm.npy", atm_rms)
    (tmp / SUMMARY).write_text(json.dumps(summary, indent=2, allow_nan=True) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t_ms = np.arange(cfg["steps"]) * 1e3 / cfg["frame_rate_hz"]
    fig, ax = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    ax[0].semilogy(t_ms, atm_rms, color="0.6", lw=1, label="open loop")
    for lp in loops:
        s = summary["reconstructors"][lp.name]
        lab = f"{lp.name}: {s['residual_nm_mean']:.1f} nm, SR_H {s['strehl_h_long']:.3f}" + (" (diverged)" if s["diverged"] else "")
        ax[0].semilogy(t_ms, lp.residual_nm, lw=1, label=lab)
        ax[1].plot(t_ms, lp.strehl_h, lw=1, label=lp.name)
    ax[0].axvline(cfg["transient_steps"] * 1e3 / cfg["frame_rate_hz"], color="k", ls=":", lw=0.8)
    ax[0].set_ylabel("residual RMS (nm)")
    ax[0].legend(fontsize=8)
    a = cfg["atmosphere"]
    ax[0].set_title(f"seeing {summary['seeing_arcsec']:.2f}\" (r0 {a['r0_m']:.3f} m), L0 {a['L0_m']:g} m, "
                    f"mag {cfg['wfs']['magnitude']:g}, gain {cfg['controller']['gain']:g}, "
                    f"delay {cfg['controller']['delay_frames']}", fontsize=9)
    ax[1].set_ylabel("H-band Strehl (instantaneous)")
    ax[1].set_xlabel("time (ms)")
    ax[1].set_ylim(0, 1)
    fig.tight_layout()
    fig.savefig(tmp / "residual.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4))
    for lp in loops:
        ax.hist(lp.latency_us[np.isfinite(lp.latency_us)], bins=60, histtype="step", label=lp.name)
    ax.set_xlabel("reconstruction latency per step (us)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(tmp / "latency.png", dpi=110)
    plt.close(fig)


def _commit(tmp: Path, out: Path):
    """tmp -> out; a previous pwfs-loop output at out is replaced, anything else there is refused."""
    if out.exists():
        old = out.with_name(out.name + f".old-{os.getpid()}")
        os.rename(out, old)
        os.rename(tmp, out)
        shutil.rmtree(old)
    else:
        os.rename(tmp, out)


def check_out_dir(out: Path):
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / SUMMARY).is_file())):
        raise ConfigError(f"--out {out} exists and is not an earlier pwfs-loop output (no {SUMMARY})")


def run(cfg: dict, out: Path, log=print) -> dict:
    out = Path(out)
    check_out_dir(out)
    a = cfg["atmosphere"]
    if a["seeing_arcsec"] is not None:
        a["r0_m"] = seeing_to_r0(a["seeing_arcsec"])
    info = _check_inputs(cfg)
    try:
        optics = Optics(cfg["calib"], cfg["dm"]["n_modes"], cfg["strehl"]["wavelength_nm"], cfg["strehl"]["pad"])
    except ValueError as e:
        raise ConfigError(str(e)) from None
    rt0 = Runtime(cfg["runtime_so"])
    names = _pick_reconstructors(cfg, rt0)
    meta = json.loads((Path(cfg["calib"]) / "metadata.json").read_text())
    D = float(meta["params"]["diameter_m"])
    P = optics.P
    if rt0.frame_shape != tuple(meta["detector_shape"]):
        raise ConfigError(f"the model's frame {rt0.frame_shape} is not the calibration's {meta['detector_shape']}")
    steps, T = cfg["steps"], cfg["threads"]
    plan = _record_plan(cfg, names, out.absolute())
    loops = []
    for i, name in enumerate(names):
        rt = rt0 if i == 0 else Runtime(cfg["runtime_so"])
        wfs = Wfs(cfg["calib"], cfg["wfs"]["monochromatic"], so_path=cfg["sim_so"])
        if (wfs.pupil_px, wfs.detector_px) != (P, rt.frame_shape[0]):
            raise ConfigError("the simulator's geometry does not match the calibration's")
        loops.append(ClosedLoop(name, cfg, optics, wfs, rt, steps))
        if plan is not None and plan[0] == name:
            loops[-1].record(plan[1])
            recorder = loops[-1]
    atm = Atmosphere(a["r0_m"], a["L0_m"], a["layers"], P, P / D, cfg["seed"], a["screen_px"])
    dt = 1.0 / cfg["frame_rate_hz"]
    atm_rms = np.zeros(steps)
    t_atm = np.zeros(steps)
    log(f"pwfs-loop: {steps} steps, reconstructors {', '.join(names)}, r0 {a['r0_m']:.3f} m "
        f"({r0_to_seeing(a['r0_m']):.2f}\"), magnitude {cfg['wfs']['magnitude']:g}, {optics.n_ctrl} modes, "
        f"{T} thread(s)")
    t_start = time.perf_counter()
    pool = ThreadPoolExecutor(max_workers=T) if T > 1 else None
    try:
        for k in range(steps):
            ta = time.perf_counter()
            opd = atm.opd(k * dt).ravel()[optics.idx]
            opd = opd - opd.mean()
            t_atm[k] = time.perf_counter() - ta
            atm_rms[k] = math.sqrt(float(np.mean(opd * opd)))
            if pool is None:
                for lp in loops:
                    lp.step(k, opd)
            else:
                list(pool.map(lambda lp: lp.step(k, opd), loops))
            if all(lp.diverged for lp in loops):
                atm_rms[k + 1:] = np.nan
                break
            if (k + 1) % max(1, steps // 10) == 0:
                log("  step %d/%d: %s" % (k + 1, steps, ", ".join(
                    f"{lp.name} {lp.residual_nm[k]:.1f} nm" for lp in loops)))
    finally:
        if pool is not None:
            pool.shutdown()
    wall = time.perf_counter() - t_start
    summary = {
        "reconstructors": {lp.name: lp.summary(rt0.status_string) for lp in loops},
        "open_loop_nm_mean": float(np.nanmean(atm_rms[cfg["transient_steps"]:])),
        "seeing_arcsec": r0_to_seeing(a["r0_m"]),
        "r0_m": a["r0_m"],
        "photons_per_frame": loops[0].photons,
        "timing": {"wall_s": wall, "step_ms_mean": wall / max(1, loops[0].steps_run) * 1e3,
                   "atmosphere_ms_mean": float(np.mean(t_atm[: loops[0].steps_run]) * 1e3)},
        "runtime": {"so": cfg["runtime_so"], "model": info.get("model_name"), "build_hash": info.get("build_hash"),
                    "paths": rt0.n_modes},
        "calibration_id": loops[0].wfs.calibration_id,
        "config": cfg,
    }
    rec_tmp = None
    if plan is not None:
        # a loop that diverged keeps the maps recorded before it stopped
        n = recorder.n_recorded
        summary["record"] = {"path": cfg["record_residuals"], "reconstructor": plan[0],
                             "every": cfg["record_every"], "steps": plan[1][:n], "n_maps": n,
                             "n_planned": len(plan[1])}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        _write_outputs(tmp, cfg, loops, atm_rms, summary)
        if plan is not None:
            rec_tmp = _save_npy_tmp(Path(cfg["record_residuals"]), recorder.recorded[: recorder.n_recorded])
        _commit(tmp, out)
        if rec_tmp is not None:
            os.replace(rec_tmp, cfg["record_residuals"])
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if rec_tmp is not None:
            rec_tmp.unlink(missing_ok=True)
        raise
    for lp in loops:
        lp.rt.close()
        lp.wfs.close()
    return summary
