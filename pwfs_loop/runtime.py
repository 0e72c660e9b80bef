"""ctypes binding of the C runtime (libpwfsrec) built as a shared library (pwfs_loop/loop.mk).

    rt = Runtime("build/lib/libpwfsrec.so")            # loads the model linked into it
    modes = rt.reconstruct(frame_u16, "slopes")         # NumPy in, NumPy out, no copy of the frame
    rt.close()

The frame is passed to C by pointer: a C-contiguous uint16 (or float32) [H, W] array is not copied.
Any other dtype or layout is refused (TypeError), so nothing is converted behind the caller's back.
`out` (float32, C-contiguous, [n_modes]) is written in place when given. A status other than OK
raises RuntimeStatusError carrying the status code and pwfsrec_status_string's line.

Which paths exist and their enum values come from the sidecar libpwfsrec.so.json written when the
library is built (pwfs_loop/build_info.py reads pwfsrec.h then), never from constants here.
"""
from __future__ import annotations

import ctypes as C
import json
import os
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SO = ROOT / "build" / "lib" / "libpwfsrec.so"

STATUS_OK = 0
STATUS_SATURATED = 10
STATUS_NO_FLUX = 11


class RuntimeStatusError(RuntimeError):
    """A pwfsrec status other than OK: .status (int), .status_name (the C line)."""

    def __init__(self, status: int, message: str, where: str = ""):
        self.status = int(status)
        self.status_name = message
        super().__init__(f"{where}: {message}" if where else message)


class _Options(C.Structure):
    # pwfsrec_options (pwfsrec.h), in declaration order; every field an int.
    _fields_ = [(n, C.c_int) for n in ("threads", "start_worker", "worker_cpu", "caller_cpu", "kernels",
                                       "idle", "lock_memory", "sched_fifo")]


KERNELS = {"auto": 0, "ref": 1, "avx512": 2, "avx2": 3, "avx512bf16": 4}
IDLE_YIELD = 1


def load_info(so_path) -> dict:
    j = Path(str(so_path) + ".json")
    if not j.is_file():
        raise FileNotFoundError(f"{j} is missing: build the library with `make {so_path}`")
    return json.loads(j.read_text())


class Runtime:
    """One initialised context of the model linked into a libpwfsrec shared library."""

    def __init__(self, so_path=DEFAULT_SO, threads: int = 1, kernels: str = "auto"):
        so_path = Path(so_path)
        if not so_path.is_file():
            raise FileNotFoundError(f"{so_path} is missing: build it with `make {so_path}`")
        self.info = load_info(so_path)
        self.so_path = so_path
        self.lib = lib = C.CDLL(str(so_path.resolve()))
        lib.pwfsrec_status_string.restype = C.c_char_p
        lib.pwfsrec_status_string.argtypes = [C.c_int]
        lib.pwfsrec_ctx_bytes.restype = C.c_size_t
        lib.pwfsrec_ctx_bytes.argtypes = [C.c_void_p]
        lib.pwfsrec_options_default.argtypes = [C.POINTER(_Options)]
        lib.pwfsrec_options_default.restype = None
        lib.pwfsrec_init.argtypes = [C.c_void_p, C.c_size_t, C.c_void_p, C.POINTER(_Options)]
        lib.pwfsrec_init.restype = C.c_int
        for f in (lib.pwfsrec_reconstruct, lib.pwfsrec_reconstruct_f32):
            f.argtypes = [C.c_void_p, C.c_void_p, C.c_int, C.c_void_p, C.c_void_p]
            f.restype = C.c_int
        lib.pwfsrec_n_modes.argtypes = [C.c_void_p, C.c_int]
        lib.pwfsrec_n_modes.restype = C.c_int
        lib.pwfsrec_shutdown.argtypes = [C.c_void_p]
        lib.pwfsrec_shutdown.restype = C.c_int
        self._model = C.c_void_p(C.addressof(C.c_char.in_dll(lib, self.info["model_symbol"])))
        # frame_h, frame_w follow abi (uint32), name and hash_hex (pointers) in pwfsrec_model
        off = C.sizeof(C.c_uint32)
        off += (-off) % C.alignment(C.c_void_p) + 2 * C.sizeof(C.c_void_p)
        hw = (C.c_int32 * 2).from_address(self._model.value + off)
        self.frame_shape = (int(hw[0]), int(hw[1]))
        self.paths = {name: v for name, v in self.info["paths"].items()
                      if lib.pwfsrec_n_modes(self._model, v) > 0}
        self.n_modes = {name: int(lib.pwfsrec_n_modes(self._model, v)) for name, v in self.paths.items()}
        nbytes = int(lib.pwfsrec_ctx_bytes(self._model))
        self._mem = np.zeros(nbytes + 64, np.uint8)         # the context: 64-byte aligned inside
        self._ctx = C.c_void_p(self._mem.ctypes.data + (-self._mem.ctypes.data) % 64)
        self._ctx_bytes = nbytes
        opt = _Options()
        lib.pwfsrec_options_default(C.byref(opt))
        opt.threads = int(threads)
        opt.idle = IDLE_YIELD
        opt.worker_cpu = -1
        if kernels not in KERNELS:
            raise ValueError(f"kernels must be one of {sorted(KERNELS)}, not {kernels!r}")
        opt.kernels = KERNELS[kernels]
        self._check(lib.pwfsrec_init(self._ctx, nbytes, self._model, C.byref(opt)), "pwfsrec_init")
        self._open = True

    # ---- status -------------------------------------------------------------------------------
    def status_string(self, status: int) -> str:
        return self.lib.pwfsrec_status_string(int(status)).decode()

    def _check(self, st, where=""):
        if st != STATUS_OK:
            raise RuntimeStatusError(st, self.status_string(st), where)

    # ---- calls ----------------------------------------------------------------------------------
    def path_value(self, path: str) -> int:
        if path not in self.info["paths"]:
            raise ValueError(f"unknown path {path!r} (this runtime has {sorted(self.info['paths'])})")
        if path not in self.paths:
            raise RuntimeStatusError(6, self.status_string(6), f"path {path}")
        return self.paths[path]

    def out_array(self, path: str) -> np.ndarray:
        self.path_value(path)
        return np.empty(self.n_modes[path], np.float32)

    def reconstruct_status(self, frame: np.ndarray, path: str, out: np.ndarray) -> int:
        """The raw call: returns the status (out untouched unless OK). No allocation, no copy."""
        if not self._open:
            raise RuntimeError("the runtime context is closed")
        p = self.path_value(path)
        if not isinstance(frame, np.ndarray) or frame.shape != self.frame_shape or not frame.flags.c_contiguous:
            raise TypeError(f"frame must be a C-contiguous array of shape {self.frame_shape}")
        if not isinstance(out, np.ndarray) or out.dtype != np.float32 or out.shape != (self.n_modes[path],) \
                or not out.flags.c_contiguous or not out.flags.writeable:
            raise TypeError(f"out must be a writeable C-contiguous float32 array of shape ({self.n_modes[path]},)")
        if frame.dtype == np.uint16:
            f = self.lib.pwfsrec_reconstruct
        elif frame.dtype == np.float32:
            f = self.lib.pwfsrec_reconstruct_f32
        else:
            raise TypeError(f"frame must be uint16 or float32, not {frame.dtype}")
        return int(f(self._ctx, self._model, p, frame.ctypes.data, out.ctypes.data))

    def reconstruct(self, frame: np.ndarray, path: str = "cnn", out: np.ndarray | None = None) -> np.ndarray:
        if out is None:
            out = self.out_array(path)
        self._check(self.reconstruct_status(frame, path, out), f"reconstruct ({path})")
        return out

    def close(self):
        if getattr(self, "_open", False):
            self._open = False
            self._check(self.lib.pwfsrec_shutdown(self._ctx), "pwfsrec_shutdown")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def calibration_sha256(calib_dir) -> str:
    """The calibration hash codegen writes into the generated header (pwfs_codegen.manifest.calib_hash)."""
    from pwfs_codegen.manifest import calib_hash
    return calib_hash(os.fspath(calib_dir))
