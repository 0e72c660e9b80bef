"""The study configuration: pwfs_loop/study.json <- a --config file <- the command line's flags, each
key checked against SCHEMA (a ConfigError names the key and the bad value)."""
import copy
import json
import math
from pathlib import Path

from .config import ROOT, ConfigError, check_reconstructors, read_json_object

STUDY_FILE = Path(__file__).resolve().parent / "study.json"


def _numlist(lo, hi, lo_open=False):
    def check(key, v):
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            v = [v]
        if not isinstance(v, list) or not v:
            raise ConfigError(f"{key} must be a non-empty list of numbers, not {v!r}")
        out = []
        for x in v:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ConfigError(f"{key} must hold finite numbers, not {x!r}")
            if (x <= lo if lo_open else x < lo) or x > hi:
                raise ConfigError(f"{key}: {x!r} is outside {'(' if lo_open else '['}{lo}, {hi}]")
            out.append(float(x))
        if len(set(out)) != len(out):
            raise ConfigError(f"{key} holds a value twice: {v!r}")
        return sorted(out)
    return check


def _num(lo, hi, integer=False, lo_open=False):
    def check(key, v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or (integer and not float(v).is_integer()):
            raise ConfigError(f"{key} must be {'an integer' if integer else 'a finite number'}, not {v!r}")
        if (v <= lo if lo_open else v < lo) or v > hi:
            raise ConfigError(f"{key}: {v!r} is outside {'(' if lo_open else '['}{lo}, {hi}]")
        return int(v) if integer else float(v)
    return check


def _opt_path(key, v):
    if v is not None and (not isinstance(v, str) or not v):
        raise ConfigError(f"{key} must be null or a file name, not {v!r}")
    return v


def _obj(key, v):
    if not isinstance(v, dict):
        raise ConfigError(f"{key} must be an object (a pwfs-loop configuration), not {v!r}")
    return v


SCHEMA = {
    "loop_config": _opt_path,
    "loop": _obj,
    "seeing_arcsec": _numlist(0.05, 10),
    "magnitudes": _numlist(-10, 30),
    "reconstructors": check_reconstructors,
    "gains": _numlist(0, 2, lo_open=True),
    "scan_magnitude": _num(-10, 30),
    "transient_s": _num(0, 1e4),
    "duration_s": _num(0, 1e4, lo_open=True),
    "scan_duration_s": _num(0, 1e4, lo_open=True),
    "seed": _num(0, 2 ** 63 - 1, integer=True),
    "jobs": _num(1, 64, integer=True),
    "probe_steps": _num(0, 10_000, integer=True),
}


def load_study(config_file=None, overrides=None) -> dict:
    """study.json <- config file <- overrides -> the checked study (ConfigError on any problem)."""
    st = json.loads(STUDY_FILE.read_text())
    layers = [read_json_object(config_file, "study config")] if config_file is not None else []
    layers.append(overrides or {})
    for layer in layers:
        for k, v in layer.items():
            if k not in SCHEMA:
                raise ConfigError(f"study config: unknown key {k!r} (known: {', '.join(SCHEMA)})")
            if k == "loop" and isinstance(v, dict) and isinstance(st["loop"], dict):
                st["loop"] = _deep_merge(st["loop"], v)
            else:
                st[k] = v
    for k, check in SCHEMA.items():
        st[k] = check(k, st[k])
    if st["loop_config"] is not None:
        p = Path(st["loop_config"])
        st["loop_config"] = str(p if p.is_absolute() else ROOT / p)
    return st


def _deep_merge(a: dict, b: dict) -> dict:
    out = copy.deepcopy(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out
