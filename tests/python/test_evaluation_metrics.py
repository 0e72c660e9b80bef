"""pwfs_evaluation/metrics.py: the paper's metrics on hand-made numbers."""
import os

import numpy as np
import pytest

from pwfs_evaluation import metrics


def test_rss_residual_uses_first_modes():
    truth = np.zeros((2, 500))
    est = np.zeros((2, 500))
    est[0, :2] = [3, 4]          # 5 nm
    est[1, 399] = 2              # counts
    est[1, 400:] = 100           # beyond mode 400: ignored
    np.testing.assert_allclose(metrics.rss_residual(est, truth), [5, 2])
    np.testing.assert_allclose(metrics.error_by_mode(est, truth, 2), [np.sqrt(4.5), np.sqrt(8)])


def test_moving_average_window():
    x = np.array([5.0, 1, 4, 2, 3])           # unsorted on purpose
    y = 10 * x
    xm, ym, ys = metrics.moving_average(x, y, window=3)
    np.testing.assert_allclose(xm, [2, 3, 4])
    np.testing.assert_allclose(ym, [20, 30, 40])
    np.testing.assert_allclose(ys, np.std([10, 20, 30]))
    assert len(metrics.moving_average(np.arange(100.0), np.arange(100.0))[0]) == 80   # window 21
    with pytest.raises(ValueError):
        metrics.moving_average(np.arange(5.0), np.arange(5.0))


def test_window_stats():
    x = np.array([140, 145, 150, 155, 156.0])
    y = np.array([0, 40, 44, 48, 1000.0])
    s = metrics.window_stats(x, y)
    assert s["n"] == 3 and s["mean"] == pytest.approx(44) and s["std"] == pytest.approx(np.std([40, 44, 48]))


def test_crossover():
    x = np.linspace(0, 200, 401)
    lin = 0.5 * x                     # linear error grows fast
    cnn = 10 + 0.3 * x                # CNN: worse at low RMS, better above x = 50
    c = metrics.crossover(x, lin, cnn, window=21)
    assert c == pytest.approx(50, abs=0.5)
    assert metrics.crossover(x, lin + 100, cnn, window=21) == 5.0   # wins everywhere: the first window's x
    assert metrics.crossover(x, cnn, lin, window=21) is None                            # never at the top


def test_paper_strehl_numbers():
    g = metrics.strehl_gain(150, 71, 44)
    assert g["residual_nm"] == pytest.approx(139.27, abs=0.01)
    assert g["strehl_linear"] == pytest.approx(0.722, abs=0.001)
    # The paper's 75.6 % is the Strehl of the rounded 139 nm; 139.27 nm gives 75.5 %.
    assert g["strehl_cnn"] == pytest.approx(0.7548, abs=0.0005)
    assert metrics.marechal_strehl(139) == pytest.approx(0.756, abs=0.0005)
    assert g["efficiency_gain"] == pytest.approx(0.10, abs=0.01)
