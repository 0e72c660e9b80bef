"""The NumPy fmaf emulation (pwfs_codegen/fma.py) against C's fmaf, on constructed near-midpoint cases.

Random triples almost never hit a double-rounding case, so the cases are built so that a*b + c lies
within 2^-53 (relative) of a float32 rounding midpoint: the naive float64 route then lands exactly on
the midpoint and ties the wrong way. The test first proves the cases are hard (the naive route fails
on many of them) and then requires the emulation to match C bit for bit on all of them.
"""
import ctypes
import subprocess

import numpy as np
import pytest

from pwfs_codegen.fma import fmaf

C_SRC = r"""
#include <math.h>
#include <stddef.h>
void fmaf_array(const float *a, const float *b, const float *c, float *out, size_t n) {
    for (size_t i = 0; i < n; i++) out[i] = fmaf(a[i], b[i], c[i]);
}
"""


def _build(tmp_path, name, flags):
    src = tmp_path / f"{name}.c"
    src.write_text(C_SRC)
    lib = tmp_path / f"lib{name}.so"
    subprocess.run(["gcc", "-std=c99", "-O2", "-fPIC", "-shared", *flags, str(src), "-o", str(lib), "-lm"],
                   check=True)
    dll = ctypes.CDLL(str(lib))
    f = dll.fmaf_array
    f.restype = None
    f.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_size_t]

    def run(a, b, c):
        a, b, c = (np.ascontiguousarray(v, dtype=np.float32) for v in (a, b, c))
        out = np.empty_like(a)
        f(a.ctypes.data, b.ctypes.data, c.ctypes.data, out.ctypes.data, a.size)
        return out
    return run


@pytest.fixture(scope="module")
def c_fmaf(tmp_path_factory):
    d = tmp_path_factory.mktemp("fmaf")
    # libm's fmaf (a call) and the inlined vfmadd instruction the kernels use (-mfma).
    return {"libm": _build(d, "libm", ["-fno-builtin"]), "hw": _build(d, "hw", ["-mfma"])}


def _hard_cases(rng, n_try):
    """Triples with a*b + c within 2^-54 relative of a float32 midpoint, not on it."""
    c = rng.uniform(1.0, 2.0, n_try).astype(np.float32)
    a = rng.uniform(1.0, 2.0, n_try).astype(np.float32)
    k = rng.integers(0, 4, n_try)                                # which midpoint above c
    target = (k + 0.5) * np.ldexp(1.0, -23)                       # multiples of ulp32(c) + 1/2
    b = (target / a.astype(np.float64)).astype(np.float32)
    p = a.astype(np.float64) * b.astype(np.float64)
    s = p + c.astype(np.float64)
    naive = s.astype(np.float32)
    # keep those where the float64 sum sits exactly on a float32 midpoint (the ambiguous case)
    lo = naive.astype(np.float64)
    other = np.nextafter(naive, np.where(s > lo, np.float32(np.inf), np.float32(-np.inf))).astype(np.float64)
    on_mid = (s == (lo + other) / 2) & (p - target != 0)
    sign = rng.choice(np.array([-1.0, 1.0], dtype=np.float32), n_try)
    return (a * sign)[on_mid], b[on_mid], (c * sign)[on_mid]


def _special_cases(rng, n):
    a = rng.standard_normal(n).astype(np.float32)
    b = rng.standard_normal(n).astype(np.float32)
    cases = [
        (a, b, rng.standard_normal(n).astype(np.float32)),                    # generic
        (a, b, (-(a.astype(np.float64) * b)).astype(np.float32)),             # cancellation
        (a * np.float32(1e-20), b * np.float32(1e-20), np.zeros(n, np.float32)),  # subnormal results
        (a * np.float32(1e-19), b * np.float32(1e-19), rng.standard_normal(n).astype(np.float32) * np.float32(1e-38)),
        (a, np.zeros(n, np.float32), np.where(a > 0, np.float32(-0.0), np.float32(0.0))),  # signed zeros
        (-np.abs(a), np.zeros(n, np.float32), np.zeros(n, np.float32)),
    ]
    return [np.concatenate(v) for v in zip(*cases)]


def test_hard_cases_really_are_hard_and_emulation_matches(c_fmaf):
    rng = np.random.default_rng(12345)
    a, b, c = _hard_cases(rng, 4_000_000)
    assert a.size > 20_000, "construction produced too few near-midpoint cases"
    ref = c_fmaf["hw"](a, b, c)
    naive = (a.astype(np.float64) * b + c).astype(np.float32)
    frac_naive_wrong = np.mean(naive.view(np.uint32) != ref.view(np.uint32))
    # On these cases the double-rounding route must be visibly wrong, or the test proves nothing.
    assert frac_naive_wrong > 0.2, frac_naive_wrong
    got = fmaf(a, b, c)
    assert np.array_equal(got.view(np.uint32), ref.view(np.uint32)), \
        f"{np.sum(got.view(np.uint32) != ref.view(np.uint32))} of {a.size} differ"
    assert np.array_equal(c_fmaf["libm"](a, b, c).view(np.uint32), ref.view(np.uint32))


def test_special_cases_match_bitwise(c_fmaf):
    rng = np.random.default_rng(7)
    a, b, c = _special_cases(rng, 50_000)
    ref = c_fmaf["libm"](a, b, c)
    got = fmaf(a, b, c)
    assert np.array_equal(got.view(np.uint32), ref.view(np.uint32))
    # signed zeros survive: -|a|*0 + (+0) is +0, a*0 + (-0) keeps the product's sign
    assert np.any(np.signbit(ref[ref == 0])) and np.any(~np.signbit(ref[ref == 0]))


def test_broadcasting_shape():
    out = fmaf(np.ones((3, 1), np.float32), np.ones(4, np.float32), np.float32(1))
    assert out.shape == (3, 4) and out.dtype == np.float32 and np.all(out == 2)
