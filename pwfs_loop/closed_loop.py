"""The closed loop: atmosphere -> (minus DM) -> PWFS + EMCCD (sim_ref) -> reconstructor (libpwfsrec)
-> leaky integrator with a frame delay -> modal DM, at the frame rate.

One ClosedLoop per reconstructor, all seeing the same turbulence and the same detector-noise streams
(seed, step, pixel): the comparison between reconstructors is paired, and loops whose frames agree
draw the same noise. Each loop owns its Wfs and Runtime contexts, so loops run on separate threads;
each loop's numbers depend only on the configuration, never on the thread count.
"""
from __future__ import annotations

import math
import time

import numpy as np

from .runtime import STATUS_OK



class Optics:
    """What every loop shares, read-only: pupil, DM modes on the pupil samples, the Strehl's PSF."""

    def __init__(self, calib_dir, n_ctrl: int | None, strehl_wavelength_nm: float, pad: int):
        pupil = np.load(f"{calib_dir}/pupil.npy").astype(bool)
        kl = np.load(f"{calib_dir}/kl_modes.npy", mmap_mode="r")
        n_all = kl.shape[0]
        self.n_ctrl = n_all if n_ctrl is None else int(n_ctrl)
        if self.n_ctrl > n_all:
            raise ValueError(f"dm.n_modes ({self.n_ctrl}) exceeds the calibration's {n_all} KL modes")
        self.pupil = pupil
        self.P = pupil.shape[0]
        self.idx = np.flatnonzero(pupil.ravel())
        self.n_pup = self.idx.size
        # [n_ctrl, n_pup] float32: KL mode i on the pupil samples (orthonormal: mean over pupil = delta)
        flat = np.asarray(kl[: self.n_ctrl]).reshape(self.n_ctrl, -1)
        self.modes = np.ascontiguousarray(flat[:, self.idx], np.float32)
        del flat
        self.lam = float(strehl_wavelength_nm)
        self.N = pad * self.P
        field = np.zeros((self.N, self.N), np.complex128)
        field[: self.P, : self.P][pupil] = 1.0
        self.psf0_peak = float(np.max(np.abs(np.fft.fft2(field)) ** 2))

    def dm_opd(self, cmd: np.ndarray) -> np.ndarray:
        """DM OPD on the pupil samples (nm) of a modal command (nm RMS per KL mode)."""
        return cmd @ self.modes

    def psf(self, res_pup: np.ndarray) -> np.ndarray:
        """Normalised PSF at the Strehl wavelength (peak of the unaberrated PSF = 1)."""
        field = np.zeros((self.N, self.N), np.complex128)
        sub = field[: self.P, : self.P]
        sub[self.pupil] = np.exp(2j * math.pi / self.lam * res_pup)
        return np.abs(np.fft.fft2(field)) ** 2 / self.psf0_peak

    def to_grid(self, pup_values: np.ndarray) -> np.ndarray:
        g = np.zeros(self.P * self.P, np.float64)
        g[self.idx] = pup_values
        return g.reshape(self.P, self.P)


def gains_vector(ctrl: dict, n: int) -> np.ndarray:
    g = np.full(n, ctrl["gain"], np.float32)
    for grp in ctrl["gain_groups"]:
        g[grp["first_mode"]: min(grp["last_mode"], n - 1) + 1] = grp["gain"]
    return g


class ClosedLoop:
    def __init__(self, name: str, cfg: dict, optics: Optics, wfs, runtime, steps: int):
        self.name, self.cfg, self.optics, self.wfs, self.rt = name, cfg, optics, wfs, runtime
        n = optics.n_ctrl
        self.path = name
        self.n_path = runtime.n_modes[name]
        self.fill = self.n_path < n                    # the remaining modes come from `slopes`
        if self.fill and "slopes" not in runtime.paths:
            raise ValueError(f"{name} predicts {self.n_path} modes and the model has no slopes path for the rest")
        self.buf = runtime.out_array(name)
        self.buf_slopes = runtime.out_array("slopes") if self.fill else None
        self.meas = np.zeros(n, np.float32)
        ctrl = cfg["controller"]
        self.gain = gains_vector(ctrl, n)
        self.leak = np.float32(ctrl["leak"])
        self.delay = ctrl["delay_frames"]
        self.cmd = np.zeros(n, np.float32)             # integrator state: the last computed command
        zero_shape = np.zeros(optics.n_pup, np.float32)
        self.fifo = [(np.zeros(n, np.float32), zero_shape)] * self.delay   # (command, its DM OPD)
        self.stroke = cfg["dm"]["stroke_nm"]
        self.photons_mag = cfg["wfs"]["magnitude"]
        self.noise = cfg["wfs"]["noise"]
        self.noise_streams = cfg["wfs"]["noise_streams"]
        self.seed = cfg["seed"]
        self.adu = np.empty((wfs.detector_px,) * 2, np.uint16)
        self.frac = np.empty((wfs.detector_px,) * 2, np.float32)
        self.photons = wfs.photons(self.photons_mag)
        # per-step records
        self.residual_nm = np.full(steps, np.nan)
        self.strehl_h = np.full(steps, np.nan)
        self.latency_us = np.full(steps, np.nan)
        self.status = np.zeros(steps, np.int32)
        self.saturated = np.zeros(steps, bool)
        self.dm_rms_nm = np.full(steps, np.nan)
        self.t_frame = np.full(steps, np.nan)
        self.t_step = np.full(steps, np.nan)
        self.transient = cfg["transient_steps"]
        self.psf_sum = None
        self.n_long = 0
        dv = cfg["divergence"]
        self.div_nm, self.div_n = dv["residual_nm"], dv["consecutive_steps"]
        self.run_high = self.run_sat = 0
        self.diverged = False
        self.diverged_at = None
        self.diverged_reason = None
        self.steps_run = 0
        self.record_at = {}                            # step -> row of self.recorded
        self.recorded = None
        self.n_recorded = 0

    def record(self, steps):
        """Keep the residual map the WFS sees at these steps (float32 [len(steps), P, P], nm)."""
        self.record_at = {int(k): i for i, k in enumerate(steps)}
        self.recorded = np.zeros((len(steps), self.optics.P, self.optics.P), np.float32)

    def step(self, k: int, atm_pup: np.ndarray):
        if self.diverged:
            return
        t0 = time.perf_counter()
        applied_cmd, applied_opd = self.fifo[0]
        res = atm_pup - applied_opd
        res = res - res.mean()
        rms = float(np.sqrt(np.mean(res * res)))
        self.residual_nm[k] = rms
        self.dm_rms_nm[k] = float(np.sqrt(np.mean(applied_opd.astype(np.float64) ** 2)))
        psf = self.optics.psf(res)
        self.strehl_h[k] = float(psf.max())
        if k >= self.transient:
            self.psf_sum = psf if self.psf_sum is None else self.psf_sum + psf
            self.n_long += 1
        elif self.n_long == 0:
            # until the transient ends: kept for a loop that diverges inside it
            self.psf_early = psf if k == 0 else self.psf_early + psf
        # the WFS sees the residual
        tf = time.perf_counter()
        res_grid = self.optics.to_grid(res)
        row = self.record_at.get(k)
        if row is not None:
            self.recorded[row] = res_grid
            self.n_recorded = row + 1
        self.wfs.frame(res_grid, out=self.frac)
        if self.noise:
            self.wfs.expose(self.frac, self.photons_mag, self.seed, k, out=self.adu, streams=self.noise_streams)
            frame = self.adu
        else:
            frame = self.frac * np.float32(self.photons)
        self.t_frame[k] = time.perf_counter() - tf
        # reconstruction through the runtime (timed: the path, plus the slopes fill when needed)
        t1 = time.perf_counter_ns()
        st = self.rt.reconstruct_status(frame, self.path, self.buf)
        if st == STATUS_OK and self.fill:
            st = self.rt.reconstruct_status(frame, "slopes", self.buf_slopes)
        t2 = time.perf_counter_ns()
        self.latency_us[k] = (t2 - t1) / 1e3
        self.status[k] = st
        n = self.optics.n_ctrl
        if st == STATUS_OK:
            m = min(self.n_path, n)
            self.meas[:m] = self.buf[:m]
            if self.fill:
                self.meas[m:] = self.buf_slopes[m:n]
            new = self.leak * self.cmd + self.gain * self.meas
            opd = self.optics.dm_opd(new)
            peak = float(np.max(np.abs(opd)))
            if peak > self.stroke:                      # clip the whole command to the stroke
                s = np.float32(self.stroke / peak)
                new = new * s
                opd = opd * s
                self.saturated[k] = True
            self.cmd = new
        else:
            # reconstructor error (saturated frame, no flux, ...): hold the last command
            opd = self.fifo[-1][1]
            new = self.cmd
        self.fifo = self.fifo[1:] + [(new, opd)]
        self.steps_run = k + 1
        # divergence: residual above the threshold, or the DM at its stroke, for consecutive steps
        # (the residual criterion from the end of the transient on: a converging loop starts high)
        self.run_high = self.run_high + 1 if (rms > self.div_nm and k >= self.transient) else 0
        self.run_sat = self.run_sat + 1 if self.saturated[k] else 0
        if self.run_high >= self.div_n or self.run_sat >= self.div_n:
            self.diverged = True
            self.diverged_at = k
            what = (f"residual above {self.div_nm:g} nm" if self.run_high >= self.div_n
                    else f"DM stroke ({self.stroke:g} nm) saturated")
            self.diverged_reason = f"{what} for {self.div_n} consecutive steps"
        self.t_step[k] = time.perf_counter() - t0

    def summary(self, status_string) -> dict:
        # a loop that diverged inside the transient is judged on the steps it ran
        after = slice(self.transient if self.steps_run > self.transient else 0, self.steps_run)
        r = self.residual_nm[after]
        r = r[np.isfinite(r)]
        lat = self.latency_us[: self.steps_run]
        errs = {}
        for s in np.unique(self.status[: self.steps_run]):
            if s != STATUS_OK:
                errs[status_string(int(s))] = int(np.sum(self.status[: self.steps_run] == s))
        if self.n_long:
            long = float(self.psf_sum.max() / self.n_long)
        else:
            long = float(self.psf_early.max() / self.steps_run) if self.steps_run else float("nan")
        return {
            "strehl_h_long": long,
            "strehl_h_mean": float(np.nanmean(self.strehl_h[after])) if r.size else float("nan"),
            "residual_nm_mean": float(r.mean()) if r.size else float("nan"),
            "residual_nm_std": float(r.std()) if r.size else float("nan"),
            "diverged": bool(self.diverged),
            "diverged_at_step": self.diverged_at,
            "divergence_reason": self.diverged_reason,
            "steps_run": int(self.steps_run),
            "long_exposure_steps": int(self.n_long if self.n_long else self.steps_run),
            "error_frames": int(np.sum(self.status[: self.steps_run] != STATUS_OK)),
            "errors": errs,
            "stroke_saturated_steps": int(self.saturated.sum()),
            "modes_controlled": int(self.optics.n_ctrl),
            "modes_from_path": int(min(self.n_path, self.optics.n_ctrl)),
            "modes_from_slopes": int(max(0, self.optics.n_ctrl - self.n_path)),
            "latency_us_p50": float(np.percentile(lat, 50)),
            "latency_us_p99": float(np.percentile(lat, 99)),
            "latency_us_max": float(lat.max()),
            "wfs_frame_ms_mean": float(np.nanmean(self.t_frame[: self.steps_run]) * 1e3),
            "step_ms_mean": float(np.nanmean(self.t_step[: self.steps_run]) * 1e3),
        }
