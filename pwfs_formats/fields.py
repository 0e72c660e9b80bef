"""Checked reading of one field: a tensor file name inside a directory, a typed .npy, an integer.
Every failure is one FormatError line starting with `where` (the file and the key)."""
import os

import numpy as np

from .errors import FormatError


def npy_path(d, name, where):
    """The path of tensor file `name`, which must be a plain '<name>.npy' inside d (no directories:
    a manifest cannot point outside its model) and exist."""
    if not isinstance(name, str) or not name.endswith(".npy") or os.path.basename(name) != name:
        raise FormatError(f"{where}: tensor file must be a plain '<name>.npy' inside the model directory, "
                          f"not {name!r}")
    path = os.path.join(d, name)
    if not os.path.isfile(path):
        raise FormatError(f"{where}: {path} does not exist")
    return path


def load_npy(path, where, dtype, shape=None, ndim=None):
    """The array at path, C-contiguous, refused unless of exactly dtype (no silent conversion), of
    the shape or number of dimensions given, and finite when floating."""
    try:
        a = np.load(path, allow_pickle=False)
    except Exception as e:                                    # corrupt or not a .npy
        raise FormatError(f"{where}: cannot read {path}: {e}") from None
    if a.dtype != np.dtype(dtype):
        raise FormatError(f"{where}: {os.path.basename(path)} is {a.dtype}, expected {np.dtype(dtype)}")
    if ndim is not None and a.ndim != ndim:
        raise FormatError(f"{where}: {os.path.basename(path)} has shape {a.shape}, expected {ndim} dimensions")
    if shape is not None and tuple(a.shape) != tuple(shape):
        raise FormatError(f"{where}: {os.path.basename(path)} has shape {a.shape}, expected {tuple(shape)}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise FormatError(f"{where}: {os.path.basename(path)} holds NaN or Inf")
    return np.ascontiguousarray(a)


def int_at_least(v, where, lo=1):
    """v itself when it is a JSON integer (not a bool) >= lo."""
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        raise FormatError(f"{where}: must be an integer >= {lo}, not {v!r}")
    return v
