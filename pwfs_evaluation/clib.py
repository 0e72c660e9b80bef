"""The C library users ship, through its CLI (build/bin/pwfs-reconstruct): which model and calibration
it was built from (`pwfs-reconstruct --info`), and its output on a stack of frames."""
import json
import os
import re
import subprocess

import numpy as np

from .records import InputError

HEADER_FIELDS = (("model_name", r"\* model: (.*), sha256"), ("model_sha256", r"\* model: .*sha256 ([0-9a-f]{64})"),
                 ("calib_sha256", r"\* calibration: sha256 ([0-9a-f]{64})"),
                 ("build_hash", r"\* build hash: ([0-9a-f]{64})"), ("options", r"\* options: (.*)"))


def header_identity(path):
    """The identity a generated header's comment states (model name and hash, calibration files hash,
    options, build hash); None for a field it lacks."""
    with open(path) as f:
        head = f.read(4096)
    out = {}
    for key, pat in HEADER_FIELDS:
        m = re.search(pat, head)
        out[key] = m.group(1).strip() if m else None
    return out


def c_build_info(cli, header=None):
    """What the built CLI holds, from the JSON of `cli --info`: model name and hash, calibration files
    hash, build hash, options (storage added from them), paths, kernels, ABI. With header (the
    generated pwfsnet.h of its build), the header's hashes must be the binary's."""
    if not os.path.isfile(cli):
        raise InputError(f"{cli}: not built (run make, or pass --no-c)")
    try:
        r = subprocess.run([cli, "--info"], capture_output=True, text=True, timeout=120)
        info = json.loads(r.stdout) if r.returncode == 0 else None
    except (OSError, subprocess.TimeoutExpired, ValueError):
        info = None
    if not isinstance(info, dict) or not (info.get("model_sha256") and info.get("build_hash")):
        raise InputError(f"{cli}: cannot tell which model it was built from (`--info` gave no model "
                         f"identity: built before it had one?); rebuild with make, or pass --no-c")
    info["storage"] = (re.search(r"storage=(\S+)", info.get("options") or "") or [None, None])[1]
    info["conv_precision"] = (re.search(r"conv=(\S+)", info.get("options") or "") or [None, "fp32"])[1]
    if header:
        h = header_identity(header)
        for k in ("model_sha256", "calib_sha256", "build_hash"):
            if h[k] != info.get(k):
                raise InputError(f"{header} is not the header of {cli}'s build ({k} {str(h[k])[:16]} vs "
                                 f"{str(info.get(k))[:16]}): rebuild with make, or pass --no-c")
    return info


def check_build(cinfo, cli, model_dir, mhash, calib_dir):
    """Refuses a C library built from another model or calibration than the ones evaluated."""
    if cinfo["model_sha256"] != mhash:
        raise InputError(f"{cli} is built from model {cinfo['model_name']} "
                         f"({cinfo['model_sha256'][:16]}), not {model_dir} ({mhash[:16]}): run "
                         f"`make generate all MODEL={model_dir}`, or pass --no-c")
    from pwfs_codegen.manifest import calib_hash
    ch = calib_hash(calib_dir)
    if cinfo["calib_sha256"] != ch:
        raise InputError(f"{cli} is built with calibration {str(cinfo['calib_sha256'])[:16]}, not "
                         f"{calib_dir} ({ch[:16]}): rebuild with CALIB={calib_dir}, or pass --no-c")


def run_c(cli, frames_path, path, threads, tmpdir):
    """(modes float64 [N, n], status int32 [N]) from `pwfs-reconstruct --path path`."""
    out = os.path.join(tmpdir, f"c_{path}.npy")
    st = os.path.join(tmpdir, f"c_{path}_status.npy")
    cmd = [cli, "--frames", frames_path, "--out", out, "--path", path, "--threads", str(threads),
           "--status-out", st]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        last = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ""
        raise InputError(f"{' '.join(cmd)}: exit {r.returncode}: {last}")
    modes, status = np.load(out).astype(np.float64), np.load(st)
    os.remove(out)
    os.remove(st)
    return modes, status
