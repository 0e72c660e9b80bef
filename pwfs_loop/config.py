"""The run configuration: pwfs_loop/default.json holds every key with its default; a --config FILE holds
any subset of them (unknown keys are errors); command-line flags override both. Every value is
checked here, before anything runs. Relative input paths are taken from the repository root, the
record_residuals output from the working directory (as --out)."""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_FILE = Path(__file__).resolve().parent / "default.json"


class ConfigError(ValueError):
    pass


def _num(lo=None, hi=None, lo_open=False, integer=False, allow_none=False):
    def check(key, v):
        if v is None and allow_none:
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not float(v).is_integer()):
            raise ConfigError(f"{key} must be {'an integer' if integer else 'a number'}, not {v!r}")
        if not math.isfinite(v):
            raise ConfigError(f"{key} must be finite, not {v!r}")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise ConfigError(f"{key} must be {'>' if lo_open else '>='} {lo}, not {v!r}")
        if hi is not None and v > hi:
            raise ConfigError(f"{key} must be <= {hi}, not {v!r}")
        return int(v) if integer else float(v)
    return check


def _bool(key, v):
    if not isinstance(v, bool):
        raise ConfigError(f"{key} must be true or false, not {v!r}")
    return v


def _one_of(choices):
    def check(key, v):
        if v not in choices:
            raise ConfigError(f"{key} must be one of {', '.join(map(repr, choices))}, not {v!r}")
        return v
    return check


def _str(key, v):
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{key} must be a non-empty string, not {v!r}")
    return v


def _npy_path_or_none(key, v):
    if v is None:
        return v
    if not isinstance(v, str) or not v.endswith(".npy") or v == ".npy":
        raise ConfigError(f"{key} must be null or a path ending in .npy, not {v!r}")
    return v


# detector-noise streams of the loop's frames (Wfs.expose): one per pixel by default, "frame" is
# `pwfs-sim frame`'s single stream (pwfs_loop/src/pwfsloop_sim.c says why the loop wants the former)
NOISE_STREAMS = ("pixel", "frame")
LINEAR = ("slopes", "slopes_gc", "frame")
NEURAL = ("hybrid_gated", "hybrid", "cnn")


def check_reconstructors(key, v):
    """"auto" or a list (or comma string) of known reconstructor names, each once; shared with the study's config."""
    if v == "auto":
        return v
    if isinstance(v, str):
        v = [s.strip() for s in v.split(",")]
    if not isinstance(v, list) or not v or not all(isinstance(s, str) and s for s in v):
        raise ConfigError(f"{key} must be \"auto\" or a non-empty list of reconstructor names, not {v!r}")
    if len(set(v)) != len(v):
        raise ConfigError(f"{key} names a reconstructor twice: {v!r}")
    known = LINEAR + NEURAL
    for s in v:
        if s not in known:
            raise ConfigError(f"{key}: unknown reconstructor {s!r} (known: {', '.join(known)})")
    return v


def _layers(key, v):
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{key} must be a non-empty list of layers")
    out = []
    checks = {"weight": _num(0, lo_open=True), "speed_m_s": _num(0, 200), "direction_deg": _num(-360, 360)}
    for i, layer in enumerate(v):
        if not isinstance(layer, dict):
            raise ConfigError(f"{key}[{i}] must be an object")
        for k in layer:
            if k not in checks:
                raise ConfigError(f"{key}[{i}]: unknown key {k!r} (known: {', '.join(checks)})")
        for k in checks:
            if k not in layer:
                raise ConfigError(f"{key}[{i}]: {k} is missing")
        out.append({k: checks[k](f"{key}[{i}].{k}", layer[k]) for k in checks})
    return out


def _groups(key, v):
    """[{"first_mode": a, "last_mode": b, "gain": g}, ...]: modes a..b (0-based, inclusive) get gain g."""
    if not isinstance(v, list):
        raise ConfigError(f"{key} must be a list")
    out = []
    checks = {"first_mode": _num(0, integer=True), "last_mode": _num(0, integer=True), "gain": _num(0, 2)}
    for i, g in enumerate(v):
        if not isinstance(g, dict) or set(g) != set(checks):
            raise ConfigError(f"{key}[{i}] must be an object with exactly {', '.join(checks)}")
        e = {k: checks[k](f"{key}[{i}].{k}", g[k]) for k in checks}
        if e["last_mode"] < e["first_mode"]:
            raise ConfigError(f"{key}[{i}]: last_mode < first_mode")
        out.append(e)
    return out


def _rec_or_none(key, v):
    if v is None:
        return v
    if v not in LINEAR + NEURAL:
        raise ConfigError(f"{key}: unknown reconstructor {v!r} (known: {', '.join(LINEAR + NEURAL)})")
    return v


SCHEMA = {
    "calib": _str, "runtime_so": _str, "sim_so": _str,
    "frame_rate_hz": _num(1, 1e5),
    "steps": _num(1, 10_000_000, integer=True),
    "transient_steps": _num(0, integer=True),
    "seed": _num(0, 2 ** 63 - 1, integer=True),
    "threads": _num(1, 64, integer=True),
    "reconstructors": check_reconstructors,
    "record_residuals": _npy_path_or_none,
    "record_every": _num(1, integer=True),
    "record_reconstructor": _rec_or_none,
    "atmosphere": {
        "r0_m": _num(0.005, 10), "seeing_arcsec": _num(0.05, 10, allow_none=True),
        "L0_m": _num(0.1, 1e4), "screen_px": _num(16, 8192, integer=True), "layers": _layers,
    },
    "wfs": {"magnitude": _num(-10, 30), "noise": _bool, "noise_streams": _one_of(NOISE_STREAMS),
            "monochromatic": _bool},
    "dm": {"n_modes": _num(1, integer=True, allow_none=True), "stroke_nm": _num(0, lo_open=True)},
    "controller": {"gain": _num(0, 2), "gain_groups": _groups, "leak": _num(0, 1),
                   "delay_frames": _num(1, 100, integer=True)},
    "divergence": {"residual_nm": _num(0, lo_open=True), "consecutive_steps": _num(1, integer=True)},
    "strehl": {"wavelength_nm": _num(100, 1e5), "pad": _num(2, 8, integer=True)},
}


def _merge(base, over, schema, prefix=""):
    for k, v in over.items():
        key = prefix + k
        if k not in schema:
            raise ConfigError(f"unknown key {key!r}")
        if isinstance(schema[k], dict):
            if not isinstance(v, dict):
                raise ConfigError(f"{key} must be an object")
            _merge(base[k], v, schema[k], key + ".")
        else:
            base[k] = v


def _validate(cfg, schema, prefix=""):
    for k, check in schema.items():
        key = prefix + k
        if k not in cfg:
            raise ConfigError(f"{key} is missing")
        if isinstance(check, dict):
            _validate(cfg[k], check, key + ".")
        else:
            cfg[k] = check(key, cfg[k])


def read_json_object(path, what="config file") -> dict:
    try:
        user = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{what} {path} does not exist") from None
    except (OSError, ValueError) as e:
        raise ConfigError(f"{what} {path}: {e}") from None
    if not isinstance(user, dict):
        raise ConfigError(f"{what} {path} must hold a JSON object")
    return user


def load(config_file=None, overrides: dict | None = None, user: dict | None = None) -> dict:
    """defaults <- config file <- `user` (a dict of the same form) <- overrides (dotted keys, e.g.
    {"wfs.magnitude": 9}) -> checked config."""
    cfg = json.loads(DEFAULT_FILE.read_text())
    if config_file is not None:
        _merge(cfg, read_json_object(config_file), SCHEMA)
    if user is not None:
        if not isinstance(user, dict):
            raise ConfigError("the loop configuration must be a JSON object")
        _merge(cfg, copy.deepcopy(user), SCHEMA)
    for dotted, v in (overrides or {}).items():
        node, parts = cfg, dotted.split(".")
        for p in parts[:-1]:
            node = node[p]
        node[parts[-1]] = v
    cfg = copy.deepcopy(cfg)
    _validate(cfg, SCHEMA)
    # the transient is at most half the run, so a short run (--steps 40) still has a long exposure
    cfg["transient_steps"] = min(cfg["transient_steps"], cfg["steps"] // 2)
    for k in ("calib", "runtime_so", "sim_so"):
        p = Path(cfg[k])
        cfg[k] = str(p if p.is_absolute() else ROOT / p)
    if cfg["record_residuals"] is not None:
        # an output named on the command line, like --out: relative to the working directory
        cfg["record_residuals"] = str(Path(cfg["record_residuals"]).absolute())
        if Path(cfg["record_residuals"]).is_dir():
            raise ConfigError(f"record_residuals {cfg['record_residuals']} is a directory")
        n = (cfg["steps"] - cfg["transient_steps"]) // cfg["record_every"]
        if n < 1:
            raise ConfigError(f"record_every {cfg['record_every']} records no map in the "
                              f"{cfg['steps'] - cfg['transient_steps']} steps after the transient")
    return cfg
