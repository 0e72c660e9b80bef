"""Exact emulation of C's fmaf (binary32 fused multiply-add, round to nearest even) in NumPy.

Why not float32(float64(a)*b + c): that rounds twice (to float64, then to float32) and differs from
fmaf on near-midpoint cases. The exact recipe (docs/arithmetic.md, section 1):
  1. p = a*b in float64 is exact: two 24-bit significands give at most 48 bits.
  2. s = p + c in float64 with TwoSum, so e = (p + c) - s exactly.
  3. s is rounded to odd: when e != 0 and s's last significand bit is 0, step s one ulp towards
     the exact value. Rounding to odd at 53 bits and then to nearest at 24 bits (53 >= 2*24 + 2)
     gives the correctly rounded float32 of p + c.
  4. the result is float32(s_odd).
Everything is vectorised: a, b, c broadcast against each other, one call per chain step.
fma_odd returns s_odd itself, so that other roundings of the exact a*b + c (the bf16 chain's step
with an unbounded exponent, pwfs_codegen/golden.py) can be derived from it.
"""
import numpy as np

_ONE = np.int64(1)


def fma_odd(a, b, c):
    """float64 s_odd: a*b + c for float32 arrays a, b, c (broadcast), rounded to odd at 53 bits (steps
    1-3). Any rounding to 24 bits (RN32, or RN at 24 bits with an unbounded exponent) of s_odd is that
    rounding of the exact a*b + c, since 53 >= 2*24 + 2. Non-finite sums are returned as float64 gives
    them."""
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    c = np.asarray(c, dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        p = a.astype(np.float64) * b.astype(np.float64)       # exact
        c64 = c.astype(np.float64)
        s = p + c64
        # TwoSum (Knuth): e is the exact rounding error of s = p + c.
        bb = s - p
        e = (p - (s - bb)) + (c64 - bb)
        bits = s.view(np.int64) if s.ndim else np.array(s).view(np.int64)
        # Round to odd: only inexact sums with an even last bit move, one ulp towards p + c.
        # In the integer view of a double, +1 moves away from zero, -1 towards it.
        fix = (e != 0) & ((bits & _ONE) == 0) & np.isfinite(s)
        step = np.where(np.signbit(e) == np.signbit(s), _ONE, -_ONE)
        bits = np.where(fix, bits + step, bits)
        return bits.view(np.float64)


def fmaf(a, b, c):
    """Correctly rounded float32(a*b + c) for float32 arrays a, b, c (broadcast)."""
    return fma_odd(a, b, c).astype(np.float32)
