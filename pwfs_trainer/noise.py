"""Fresh detector noise in PyTorch: the EMCCD of sim_ref/src/detector.c, drawn anew per sample and
per epoch from a dataset's noiseless frames (frames_noiseless.npy, fractions of the entering photons).

Per pixel, as detector.c (docs/optics.md, "Photometry and detector"):
    mean_e = n_photons * frac + dark_e                       (float64)
    n      ~ Poisson(mean_e)
    e      = em_gain * Gamma(n, 1) if n > 0 else 0           (EMCCD multiplication)
    e     += read_noise_e * N(0, 1)                          (output read noise)
    ADU    = clip(floor(e / e_per_adu + 0.5), 0, 65535)
The photon count follows from the magnitude as params.c's pwfs_params_photons does, with every
constant read from the dataset's metadata.json "params" (a dataset may set its own photometry and
detector). The draws are a function of one integer seed (torch's generator state inside
fork_rng), so a resumed run replays its noise.
"""
import math
from dataclasses import dataclass

import torch

from pwfs_formats import params
from pwfs_formats.quadrant import to_layout  # noqa: F401  (works on torch tensors too)

PHOTOMETRY = ("zero_point_ph_s_m2_nm", "bandwidth_nm", "diameter_m", "obstruction_m", "throughput",
              "frame_time_s")
DETECTOR = ("em_gain", "read_noise_e", "e_per_adu", "dark_e")


@dataclass(frozen=True)
class Detector:
    em_gain: float
    read_noise_e: float
    e_per_adu: float
    dark_e: float
    photons_mag0: float          # photons entering the pupil per frame at magnitude 0

    @classmethod
    def from_metadata(cls, meta, where="metadata.json"):
        """From a calibration's or dataset's metadata.json (its "params"). A noisy dataset records
        its magnitude and photons_per_frame: they must agree with the formula (else ValueError)."""
        p = params(meta)
        missing = [k for k in PHOTOMETRY + DETECTOR if not isinstance(p.get(k), (int, float))]
        if missing:
            raise ValueError(f"{where}: params lack {', '.join(missing)}: cannot draw detector noise")
        area = 0.25 * math.pi * (p["diameter_m"] ** 2 - p["obstruction_m"] ** 2)
        mag0 = p["zero_point_ph_s_m2_nm"] * p["bandwidth_nm"] * area * p["throughput"] * p["frame_time_s"]
        det = cls(*(float(p[k]) for k in DETECTOR), float(mag0))
        m, ph = meta.get("magnitude"), meta.get("photons_per_frame")
        if isinstance(m, (int, float)) and isinstance(ph, (int, float)):
            if abs(det.photons(m) - ph) > 1e-6 * ph:
                raise ValueError(f"{where}: photons_per_frame {ph} at magnitude {m}, but its params "
                                 f"give {det.photons(m):.9g}")
        return det

    def photons(self, magnitude):
        """Photons per frame at this magnitude (float or tensor)."""
        return self.photons_mag0 * 10.0 ** (-0.4 * magnitude)


def expose(frac, n_photons, det):
    """Noisy frames in ADU (float32 tensor of integers in [0, 65535], the shape of frac) from
    noiseless frames frac (B, H, W) and photons per frame n_photons (B,) (tensor or float). Uses
    torch's default generator of frac's device: seed it (or wrap in fork_rng) for reproducibility."""
    n_photons = torch.as_tensor(n_photons, dtype=torch.float64, device=frac.device)
    mean_e = n_photons.reshape(-1, *([1] * (frac.dim() - 1))) * frac.double() + det.dark_e
    n = torch.poisson(mean_e)
    # Gamma(0) is no electron at all; the draw at shape 1 is thrown away there.
    e = torch.where(n > 0, det.em_gain * torch._standard_gamma(n.clamp(min=1.0)), torch.zeros_like(n))
    if det.read_noise_e > 0:
        e = e + det.read_noise_e * torch.randn_like(e)
    return torch.floor(e / det.e_per_adu + 0.5).clamp_(0.0, 65535.0).float()


def draw_magnitudes(n, mag_range, generator):
    """n magnitudes uniform in [lo, hi] (lo == hi: all equal), float64."""
    lo, hi = mag_range
    return lo + (hi - lo) * torch.rand(n, dtype=torch.float64, generator=generator)


def noisy_batch(frac, det, mag_range, seed, device=None):
    """(ADU frames (B, H, W) float32, magnitudes (B,)) for noiseless frames frac: the draw is a
    function of seed only (any device gives its own but repeatable stream)."""
    frac = torch.as_tensor(frac)
    device = device or frac.device
    g = torch.Generator().manual_seed(seed)
    mags = draw_magnitudes(frac.shape[0], mag_range, g)
    devices = [device] if torch.device(device).type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(int(torch.randint(0, 2 ** 62, (1,), generator=g)))
        adu = expose(frac.to(device), det.photons(mags).to(device), det)
    return adu, mags


def reduced_intensity(frames, ref, scale):
    """x = I * (scale / sum(I)) - ref in float32 (the network input, data.reduced_intensity's
    formula) for a torch batch (B, H, W); ref = data.reference_term(I0, scale) as a tensor. The sum is
    exact (integer ADU in float64) and the product and difference are taken in float64 and rounded
    once to float32: within an ulp of the C runtime's fmaf form."""
    total = frames.double().sum(dim=(1, 2))
    if bool((total <= 0).any()):
        raise ValueError("a frame has no flux (sum <= 0)")
    s = (torch.tensor(float(scale), dtype=torch.float32) / total.float()).double()
    return (frames.double() * s[:, None, None] - ref.double()).float()
