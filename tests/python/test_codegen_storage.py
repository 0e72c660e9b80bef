"""Reduced weight storage (docs/arithmetic.md section 2): the generator's rounding to fp16 / bf16 bits
(pwfs_codegen/layout.py, storage_bits) and the golden model's own (pwfs_codegen/golden.py, round_storage),
each against outside references, bit for bit: numpy.float16 and torch.float16 for binary16,
torch.bfloat16 for bfloat16.

The two sides are written differently on purpose (NumPy's cast and a bit trick in the generator,
exact power-of-two scaling with rint in the golden model) and must not share code, or a rounding bug
would be the same in the C tables and in the golden vectors. Random values almost never sit on a
tie, so the cases are constructed: exact midpoints between neighbours with an even and with an odd
lower neighbour, one float32 ulp either side of them, carries into the exponent, float32 denormals,
fp16 subnormals, signed zeros, the largest finite values and the first ones that overflow."""
import ast
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from pwfs_codegen.golden import round_storage
from pwfs_codegen.layout import rows16, storage_bits
from pwfs_codegen.random_calib import write_calibration
from pwfs_codegen.random_model import write_model

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
f32 = np.float32


def bits32(x):
    return np.asarray(x, f32).view(np.uint32)


def f32_of(u):
    return np.asarray(u, np.uint32).view(f32)


def with_negatives(x):
    x = np.asarray(x, f32)
    return np.concatenate([x, -x])


def around(m):
    """Each float32 value, and the float32 neighbours just below and above it."""
    m = np.asarray(m, f32)
    return np.concatenate([m, np.nextafter(m, f32(-np.inf)), np.nextafter(m, f32(np.inf))])


# -- the constructed cases ------------------------------------------------------------------------------
def bf16_cases():
    """float32 patterns hi << 16 | lo: lo = 0x8000 is the tie between bf16 patterns hi and hi + 1."""
    his = [0x0000,   # zero and the float32 denormals below the smallest bf16 subnormal
           0x0001,   # the smallest bf16 subnormal (odd)
           0x0002,   # an even subnormal
           0x007F,   # the largest bf16 subnormal (odd): its tie carries into the smallest normal
           0x0080,   # the smallest normal (even)
           0x3F80, 0x3F81,   # 1.0 (even) and the next (odd)
           0x3FFF,   # odd with an all-ones significand: rounding up carries into the exponent
           0x4B00, 0x5F7F,
           0x7F7E]   # the largest even pattern below the maximum
    los = [0x0000, 0x0001, 0x7FFF, 0x8000, 0x8001, 0xC000, 0xFFFF]
    u = [(h << 16) | lo for h in his for lo in los]
    u += [0x00000001, 0x00400000, 0x007FFFFF, 0x00800000]        # float32 denormals and the smallest normal
    u += [0x7F7F0000, 0x7F7F0001, 0x7F7F7FFF]                     # round to the largest bf16, 2^128 - 2^120
    return with_negatives(f32_of(np.array(u, np.uint32)))


BF16_OVERFLOW = with_negatives(f32_of(np.array([0x7F7F8000, 0x7F7F8001, 0x7F7FFFFF], np.uint32)))


def f16_cases():
    """Exact midpoints between binary16 neighbours a and a + 1 ulp (a float32 holds them: 12 bits),
    their float32 neighbours, and the values themselves."""
    lower = np.array([0x0000,   # tie at 2^-25 between 0 and the smallest subnormal
                      0x0001,   # the smallest subnormal 2^-24 (odd)
                      0x0002, 0x0155,
                      0x03FF,   # the largest subnormal (odd): its tie carries into the smallest normal
                      0x0400,   # the smallest normal 2^-14 (even)
                      0x3BFF,   # odd, all-ones significand: carries into the exponent
                      0x3C00, 0x3C01,   # 1.0 (even) and the next (odd)
                      0x5A3B, 0x7BFE], np.uint16)
    a = lower.view(np.float16).astype(np.float64)
    b = (lower + 1).view(np.float16).astype(np.float64)
    mid = ((a + b) / 2).astype(f32)
    assert np.array_equal(mid.astype(np.float64), (a + b) / 2)      # the midpoints are exact in float32
    x = np.concatenate([around(mid), a.astype(f32), b.astype(f32)])
    x = np.concatenate([x, f32_of(np.array([0x00000001, 0x007FFFFF, 0x00800000], np.uint32)),   # float32 denormals
                        np.array([2.0 ** -26, 2.0 ** -25, 3 * 2.0 ** -26, 65504.0,
                                  np.nextafter(f32(65520.0), f32(0))], f32)])  # the last value that stays finite
    return with_negatives(x)


F16_OVERFLOW = with_negatives(np.array([65520.0, np.nextafter(f32(65520.0), f32(np.inf)), 65536.0, 1e5,
                                        np.finfo(f32).max], f32))


# -- the outside references ------------------------------------------------------------------------------
def torch_round(x, dtype):
    return torch.tensor(np.asarray(x, f32)).to(dtype).to(torch.float32).numpy()


def numpy_f16(x):
    with np.errstate(over="ignore"):
        return np.asarray(x, f32).astype(np.float16).astype(f32)


def generator_value(x, storage):
    """The generator's stored bits, widened back to float32 exactly."""
    b = storage_bits(x, storage)
    assert b.dtype == np.uint16 and b.shape == np.shape(x)
    if storage == "fp16":
        return b.view(np.float16).astype(f32)
    return f32_of(b.astype(np.uint32) << 16)


def assert_same_bits(got, want, x, what):
    bad = bits32(got) != bits32(want)
    assert not bad.any(), (f"{what}: {int(bad.sum())} of {bad.size} differ, first at x = {x[bad][0]!r} "
                           f"(bits {bits32(x)[bad][0]:#010x}): got {got[bad][0]!r}, want {want[bad][0]!r}")


# -- rounding, bit for bit ---------------------------------------------------------------------------------
def test_the_cases_are_hard():
    """The constructed cases sit where truncation and round-half-up go wrong: ties of both parities,
    and the signed zeros the formats keep."""
    x = bf16_cases()
    ref = torch_round(x, torch.bfloat16)
    truncated = f32_of(bits32(x) & np.uint32(0xFFFF0000))
    half_up = f32_of((bits32(x) + np.uint32(0x8000)) & np.uint32(0xFFFF0000))
    assert (bits32(truncated) != bits32(ref)).sum() > 50 and (bits32(half_up) != bits32(ref)).sum() > 10
    ties = (bits32(x) & 0xFFFF) == 0x8000
    up = np.abs(ref[ties]) > np.abs(x[ties])
    assert up.any() and (~up).any()                          # ties round both ways (to even)
    h = f16_cases()
    ref16 = numpy_f16(h)
    assert (bits32(ref16) != bits32(h)).sum() > 40
    assert (np.signbit(ref16) & (ref16 == 0)).any()              # negative zeros come out
    assert np.all(np.isfinite(ref16)) and np.all(np.isfinite(ref))


def test_bf16_generator_and_golden_match_torch():
    x = bf16_cases()
    ref = torch_round(x, torch.bfloat16)
    assert_same_bits(generator_value(x, "bf16"), ref, x, "generator bf16 vs torch.bfloat16")
    assert_same_bits(round_storage(x, "bf16"), ref, x, "golden bf16 vs torch.bfloat16")


def test_fp16_generator_and_golden_match_numpy_and_torch():
    x = f16_cases()
    ref = numpy_f16(x)
    assert_same_bits(torch_round(x, torch.float16), ref, x, "torch.float16 vs numpy.float16")
    assert_same_bits(generator_value(x, "fp16"), ref, x, "generator fp16 vs numpy.float16")
    assert_same_bits(round_storage(x, "fp16"), ref, x, "golden fp16 vs numpy.float16")


@pytest.mark.parametrize("storage, dtype", [("bf16", torch.bfloat16), ("fp16", torch.float16)])
def test_both_sides_agree_on_random_patterns(storage, dtype):
    """Every float32 exponent, both signs, random significands (and one in 2^8 of them a tie)."""
    rng = np.random.default_rng(1)
    u = rng.integers(0, 2 ** 32, 400_000, dtype=np.uint64).astype(np.uint32)
    u[::256] = (u[::256] & np.uint32(0xFFFF0000)) | np.uint32(0x8000)
    x = f32_of(u)
    limit = 3.39e38 if storage == "bf16" else 65519.0
    x = x[np.isfinite(x) & (np.abs(x) < limit)]
    if storage == "fp16":               # most patterns are huge: add the range fp16 resolves
        x = np.concatenate([x, (rng.standard_normal(200_000) * 10.0 ** rng.uniform(-9, 4, 200_000)).astype(f32)])
    ref = torch_round(x, dtype)
    assert_same_bits(generator_value(x, storage), ref, x, f"generator {storage}")
    assert_same_bits(round_storage(x, storage), ref, x, f"golden {storage}")


def test_fp32_is_stored_as_is():
    x = np.concatenate([bf16_cases(), f16_cases()])
    assert_same_bits(storage_bits(x, "fp32"), x, x, "generator fp32")
    assert_same_bits(round_storage(x, "fp32"), x, x, "golden fp32")


# -- refusals ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("storage, over, dtype", [("fp16", F16_OVERFLOW, torch.float16),
                                                  ("bf16", BF16_OVERFLOW, torch.bfloat16)])
def test_overflow_is_refused_by_both(storage, over, dtype):
    assert np.all(np.isinf(torch_round(over, dtype)))          # the references make them infinite
    for v in over:
        w = np.array([[0.5, v], [1.0, 2.0]], f32)
        with pytest.raises(ValueError, match="weight \\[0, 1\\].*infinity") as e:
            storage_bits(w, storage)
        assert "\n" not in str(e.value)
        with pytest.raises(ValueError, match="infinity"):
            round_storage(w, storage)


@pytest.mark.parametrize("storage", ["fp32", "fp16", "bf16"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_weights_are_refused_by_both(storage, bad):
    w = np.array([1.0, bad, 0.0], f32)
    with pytest.raises(ValueError, match="weight \\[1\\] is .*finite"):
        storage_bits(w, storage)
    with pytest.raises(ValueError, match="NaN or infinite"):
        round_storage(w, storage)


def test_rows16_pads_with_positive_zero_bits():
    w = np.array([[-0.0, 1.5], [np.nextafter(f32(1), f32(2)), -2.0 ** -140]], f32)
    for storage in ("fp16", "bf16"):
        blocked, nb = rows16(w, storage)
        assert nb == 1 and blocked.shape == (1, 2, 16) and blocked.dtype == np.uint16
        assert np.array_equal(blocked[0, :, :2].T, storage_bits(w, storage))
        assert not blocked[0, :, 2:].any()
        assert blocked[0, 0, 0] == 0x8000                      # -0.0 keeps its sign


def codegen(*args):
    return subprocess.run([sys.executable, "-m", "pwfs_codegen", *map(str, args)], cwd=ROOT, capture_output=True, text=True)


@pytest.mark.parametrize("storage, value", [("fp16", 65520.0), ("bf16", -3.4e38)])
def test_codegen_refuses_a_layer_that_overflows_in_one_line(tmp_path, storage, value):
    write_calibration(str(tmp_path / "cal"), 31, n_modes=12, det_px=40, pupil_px=16, offset_px=10)
    write_model(str(tmp_path / "m"), 32, channels=3, blocks=1, kernel=3, n_modes=10, calib=str(tmp_path / "cal"))
    fc = json.loads((tmp_path / "m" / "manifest.json").read_text())["layers"][-1]
    w = np.load(tmp_path / "m" / fc["weight"])
    w[3, 5] = value
    np.save(tmp_path / "m" / fc["weight"], w)
    out = tmp_path / "g"
    r = codegen("generate", "--model", tmp_path / "m", "--out", out, "--storage", storage)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert f"layer {fc['name']!r}: weight [3, 5] = " in lines[0] and "infinity" in lines[0], lines[0]
    assert not out.exists()
    assert codegen("generate", "--model", tmp_path / "m", "--out", out, "--storage", "fp32").returncode == 0


# -- independence -----------------------------------------------------------------------------------------
def _codegen_imports(name):
    tree = ast.parse(open(os.path.join(ROOT, "pwfs_codegen", name + ".py")).read())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            found |= {node.module} if node.module else {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("pwfs_codegen"):
            found.add(node.module.split(".", 1)[1] if "." in node.module else "")
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".", 1)[1] for a in node.names if a.name.startswith("pwfs_codegen.")}
    # `from . import GENERATOR_VERSION` names the package's attribute, not a module
    return {m for m in found if os.path.isfile(os.path.join(ROOT, "pwfs_codegen", m + ".py"))}


def test_generator_and_golden_model_share_no_code():
    """The generator's modules reach the golden model by no import, not even a lazy one; the golden
    model imports nothing of the codegen package but the exact fmaf emulation."""
    generator = ["__main__", "generate", "layout", "emit", "manifest", "linear_base", "fingerprint"]
    seen, todo = set(), list(generator)
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += list(_codegen_imports(m))
    assert "golden" not in seen and "golden_vectors" not in seen, sorted(seen)
    assert _codegen_imports("golden") <= {"fma"}
