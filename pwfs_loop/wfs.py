"""The PWFS of sim_ref through ctypes (build/lib/libpwfsloop_sim.so, pwfs_loop/src/pwfsloop_sim.c): the
modulated polychromatic pyramid and the EMCCD, exactly the chain of `pwfs-sim frame`.

    w = Wfs("build/calib/default")
    frac = w.frame(opd_nm)                        # noiseless, fractions of the entering photons
    adu = w.expose(frac, magnitude=8, seed=S, index=i)   # uint16 ADU, noise stream (S, i)
    adu = w.expose(frac, 8, S, i, streams="pixel")         # one stream per pixel (S, i, pixel)

Arrays go to C by pointer (float64 OPD [P, P], float32 / uint16 frames), without copies when they
already have that dtype and layout. One Wfs per thread: each holds its own FFT work arrays.
"""
from __future__ import annotations

import ctypes as C
import threading
from pathlib import Path

import numpy as np

from .config import NOISE_STREAMS

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SO = ROOT / "build" / "lib" / "libpwfsloop_sim.so"
_new_lock = threading.Lock()     # FFTW planning inside pwfs_pyramid_new is not thread-safe
_libs = {}


def _lib(so_path):
    so_path = Path(so_path).resolve()
    if so_path not in _libs:
        if not so_path.is_file():
            raise FileNotFoundError(f"{so_path} is missing: build it with `make {so_path}`")
        lib = C.CDLL(str(so_path))
        lib.pwfsloop_sim_new.restype = C.c_void_p
        lib.pwfsloop_sim_new.argtypes = [C.c_char_p, C.c_int, C.c_char_p, C.c_size_t]
        lib.pwfsloop_sim_free.argtypes = [C.c_void_p]
        lib.pwfsloop_sim_free.restype = None
        lib.pwfsloop_sim_geometry.argtypes = [C.c_void_p, C.POINTER(C.c_int)]
        lib.pwfsloop_sim_geometry.restype = None
        lib.pwfsloop_sim_id.argtypes = [C.c_void_p, C.c_char_p]
        lib.pwfsloop_sim_id.restype = None
        lib.pwfsloop_sim_photons.argtypes = [C.c_void_p, C.c_double]
        lib.pwfsloop_sim_photons.restype = C.c_double
        lib.pwfsloop_sim_frame.argtypes = [C.c_void_p, C.c_void_p, C.c_void_p]
        lib.pwfsloop_sim_frame.restype = None
        lib.pwfsloop_sim_expose.argtypes = [C.c_void_p, C.c_void_p, C.c_double, C.c_ulonglong, C.c_ulonglong,
                                            C.c_void_p]
        lib.pwfsloop_sim_expose.restype = None
        lib.pwfsloop_sim_expose_per_pixel.argtypes = lib.pwfsloop_sim_expose.argtypes
        lib.pwfsloop_sim_expose_per_pixel.restype = None
        _libs[so_path] = lib
    return _libs[so_path]


class Wfs:
    def __init__(self, calib_dir, monochromatic: bool = False, so_path=DEFAULT_SO):
        self.lib = _lib(so_path)
        err = C.create_string_buffer(512)
        with _new_lock:
            h = self.lib.pwfsloop_sim_new(str(calib_dir).encode(), int(bool(monochromatic)), err, 512)
        if not h:
            raise ValueError(f"calibration {calib_dir}: {err.value.decode()}")
        self._h = C.c_void_p(h)
        g = (C.c_int * 4)()
        self.lib.pwfsloop_sim_geometry(self._h, g)
        self.pupil_px, self.detector_px, self.n_modes, self.n_valid = (int(v) for v in g)
        idb = C.create_string_buffer(17)
        self.lib.pwfsloop_sim_id(self._h, idb)
        self.calibration_id = idb.value.decode()

    def photons(self, magnitude: float) -> float:
        return float(self.lib.pwfsloop_sim_photons(self._h, float(magnitude)))

    def frame(self, opd_nm: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Noiseless frame [H, W] float32 (fractions of the entering photons) from OPD [P, P] nm."""
        opd = np.ascontiguousarray(opd_nm, np.float64)   # no copy when already float64 C-order
        if opd.shape != (self.pupil_px, self.pupil_px):
            raise ValueError(f"OPD must be [{self.pupil_px}, {self.pupil_px}], got {opd.shape}")
        if not np.all(np.isfinite(opd)):
            raise ValueError("OPD holds a non-finite value")
        if out is None:
            out = np.empty((self.detector_px, self.detector_px), np.float32)
        assert out.dtype == np.float32 and out.flags.c_contiguous and out.shape == (self.detector_px,) * 2
        self.lib.pwfsloop_sim_frame(self._h, opd.ctypes.data, out.ctypes.data)
        return out

    def expose(self, frac: np.ndarray, magnitude: float, seed: int, index: int = 0,
               out: np.ndarray | None = None, streams: str = "frame") -> np.ndarray:
        """EMCCD frame (uint16 ADU) of a noiseless frame at a magnitude. streams "frame": one noise
        stream (seed, index), `pwfs-sim frame`'s; "pixel": one stream per pixel (seed, index, pixel),
        so that a pixel's noise depends on its own photon count only (pwfsloop_sim.c)."""
        if streams not in NOISE_STREAMS:
            raise ValueError(f"streams must be one of {', '.join(NOISE_STREAMS)}, not {streams!r}")
        frac = np.ascontiguousarray(frac, np.float32)
        if frac.shape != (self.detector_px, self.detector_px):
            raise ValueError(f"frame must be [{self.detector_px}, {self.detector_px}], got {frac.shape}")
        if out is None:
            out = np.empty(frac.shape, np.uint16)
        assert out.dtype == np.uint16 and out.flags.c_contiguous and out.shape == frac.shape
        fn = self.lib.pwfsloop_sim_expose if streams == "frame" else self.lib.pwfsloop_sim_expose_per_pixel
        fn(self._h, frac.ctypes.data, self.photons(magnitude), int(seed), int(index), out.ctypes.data)
        return out

    def close(self):
        if getattr(self, "_h", None):
            self.lib.pwfsloop_sim_free(self._h)
            self._h = None

    def __del__(self):
        self.close()
