"""pwfs_loop/atmosphere.py: von Karman statistics of the screens and exact frozen-flow translation."""
import math

import numpy as np

from pwfs_loop.atmosphere import Atmosphere, bessel_k, seeing_to_r0, von_karman_psd, von_karman_structure_function

R0, L0, PX_PER_M = 0.15, 25.0, 22.0


def test_structure_function_matches_von_karman_over_0p1_to_4_m():
    lags = np.array([3, 5, 11, 22, 44, 66, 88])          # 0.14 .. 4.0 m at 22 px/m
    acc = np.zeros(len(lags))
    n = 80
    for s in range(n):
        a = Atmosphere(R0, L0, [{"weight": 1, "speed_m_s": 10, "direction_deg": 30}], 176, PX_PER_M, seed=s,
                       screen_px=256)
        ph = a.opd(0.0) * 2 * math.pi / 500.0              # rad at 500 nm
        for i, k in enumerate(lags):
            acc[i] += 0.5 * (np.mean((ph[:, k:] - ph[:, :-k]) ** 2) + np.mean((ph[k:] - ph[:-k]) ** 2))
    ratio = acc / n / von_karman_structure_function(lags / PX_PER_M, R0, L0)
    assert np.all(np.abs(ratio - 1) < 0.05), ratio


def test_structure_function_formula_against_the_psd_integral_and_kolmogorov():
    # D(r) = 4 pi int f PSD(f) (1 - J0(2 pi f r)) df, with J0 by its integral: independent of K_5/6
    f = np.logspace(-5, 3, 100001)
    t = np.linspace(0, math.pi, 401)
    for r in (0.1, 1.0, 4.0):
        j0 = np.trapezoid(np.cos(np.outer(2 * math.pi * f * r, np.sin(t))), t, axis=1) / math.pi
        d = np.trapezoid(4 * math.pi * f * von_karman_psd(f, R0, L0) * (1 - j0), f)
        assert abs(von_karman_structure_function(r, R0, L0)[0] / d - 1) < 2e-3
    # L0 -> infinity: 6.88 (r/r0)^(5/3)
    assert abs(von_karman_structure_function(0.3, R0, 1e6)[0] / (6.88 * (0.3 / R0) ** (5 / 3)) - 1) < 0.01
    # K_nu at a tabulated value: K_{1/2}(x) = sqrt(pi / 2x) e^-x
    assert abs(bessel_k(0.5, 1.3)[0] / (math.sqrt(math.pi / 2.6) * math.exp(-1.3)) - 1) < 1e-6


def test_seeing_and_r0():
    assert abs(seeing_to_r0(0.674) - 0.15) < 1e-3


LAYERS = [{"weight": 0.6, "speed_m_s": 1000.0 / PX_PER_M, "direction_deg": 0.0},   # 1 px per ms
          {"weight": 0.4, "speed_m_s": 0.0, "direction_deg": 0.0}]


def test_frozen_flow_is_an_exact_translation():
    # one layer moving +x by exactly 1 px per ms, one static: opd(t + 1 ms) = opd(t) moved by 1 px
    move = Atmosphere(R0, L0, LAYERS[:1], 64, PX_PER_M, seed=3, screen_px=128)
    a0, a1 = move.opd(0.0), move.opd(1e-3)
    assert np.max(np.abs(a1[:, 1:] - a0[:, :-1])) < 1e-3 * np.std(a0)
    # two half-pixel steps = one pixel step (sub-pixel shifts compose exactly)
    half = move.opd(0.5e-3)
    again = Atmosphere(R0, L0, [{"weight": 0.6, "speed_m_s": 500.0 / PX_PER_M, "direction_deg": 0.0}], 64, PX_PER_M,
                       seed=3, screen_px=128)
    assert np.allclose(again.opd(1e-3), half, atol=1e-3 * np.std(a0))
    # a half-pixel shift is not the mean of the neighbours (it is a Fourier shift, not an interpolation)
    assert np.max(np.abs(half[:, 1:] - 0.5 * (a0[:, 1:] + a0[:, :-1]))) > 1e-3 * np.std(a0)
    # the static layer does not move; the same seed gives the same screens
    still = Atmosphere(R0, L0, LAYERS[1:], 64, PX_PER_M, seed=3, screen_px=128)
    assert np.array_equal(still.opd(0.0), still.opd(0.37))
    assert np.array_equal(Atmosphere(R0, L0, LAYERS, 64, PX_PER_M, seed=9, screen_px=128).opd(0.01),
                          Atmosphere(R0, L0, LAYERS, 64, PX_PER_M, seed=9, screen_px=128).opd(0.01))


def test_layer_weights_share_the_variance():
    # r0 scales as (sum of weights)^(-3/5): two layers of weight 1/2 each have the variance of one
    one = Atmosphere(R0, L0, [{"weight": 1, "speed_m_s": 0, "direction_deg": 0}], 64, PX_PER_M, seed=1, screen_px=128)
    two = Atmosphere(R0, L0, [{"weight": 1, "speed_m_s": 0, "direction_deg": 0}] * 2, 64, PX_PER_M, seed=1,
                     screen_px=128)
    assert np.allclose(np.sum(np.abs(one.spectra[0]) ** 2), 2 * np.sum(np.abs(two.spectra[0]) ** 2), rtol=1e-5)
