"""pwfs_trainer/gains.py: the torch slopes reconstructor against pwfs-sim's linear_slopes.npy (float32
rounding), the bin rule, the least-squares gains, and the optical-gain loss the scheduled table
corrects on real frames (the conftest's reduced-grid calibration)."""
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
from pwfs_trainer import gains


@pytest.fixture(scope="module")
def noisy_set(sim, calib, tmp_path_factory):
    out = tmp_path_factory.mktemp("trainer_gains") / "ds"
    sim.run("dataset", "--calib", calib.path, "--out", out, "--frames", 600, "--magnitude", 8,
            "--seed", 31, "--save-noiseless", "--threads", 2)
    return out


def test_slopes_estimate_matches_sim(calib, noisy_set):
    frames = np.load(noisy_set / "frames.npy")
    ref = np.load(noisy_set / "linear_slopes.npy")                       # (N, 100) float32 sgemv
    lin = gains.SlopesLinear(calib.path, ref.shape[1])
    chat = lin(torch.from_numpy(frames.astype(np.float32))).numpy()
    # Scale of the float32 sums: |R| |s| per mode; sgemv's rounding is a few ulp of it.
    s = lin.slopes(torch.from_numpy(frames.astype(np.float32))).double()
    bound = (s.abs() @ lin.R.abs().T).numpy()
    err = np.abs(chat - ref)
    assert (err <= 4e-6 * bound + 1e-6).all(), float((err / (bound + 1e-30)).max())
    assert np.abs(ref).max() > 50          # real signals, not zeros
    # The slopes themselves: one frame by hand, with the docs/optics.md formula.
    f, v = frames[0].astype(np.float64).ravel(), calib.valid_pixels.astype(np.int64)
    i1, i2, i3, i4 = (f[v[k]] for k in range(4))
    n = (i1 + i2 + i3 + i4).mean()
    by_hand = np.concatenate([(i1 - i2 + i4 - i3) / n, (i1 - i4 + i2 - i3) / n]) - calib.reference_slopes
    assert np.abs(s[0].numpy() - by_hand).max() < 1e-6


def test_bin_rule_and_least_squares():
    edges = np.array([10.0, 20.0])
    rss = np.array([0.0, 9.999, 10.0, 19.0, 20.0, 1e3])
    assert gains.bin_index(rss, edges).tolist() == [0, 0, 1, 1, 2, 2]
    assert gains.bin_index(torch.tensor(rss), edges).tolist() == [0, 0, 1, 1, 2, 2]
    rng = np.random.default_rng(0)
    c = rng.normal(size=(3000, 4)) * rng.uniform(1, 100, size=(3000, 1))
    # Estimates shrink with amplitude (gain 1 / (1 + rss/200)): the per-bin gains must grow.
    chat = c / (1 + np.sqrt((c ** 2).sum(1, keepdims=True)) / 200) + rng.normal(size=c.shape) * 0.1
    t1 = gains.fit_gains(chat, c, 1)
    g = (c * chat).sum(0) / (chat ** 2).sum(0)
    assert t1.edges.size == 0 and np.allclose(t1.gains[0], g, rtol=1e-6)
    t5 = gains.fit_gains(chat, c, 5)
    r = np.sqrt((chat ** 2).sum(1))
    assert np.allclose(t5.edges, np.quantile(r, [0.2, 0.4, 0.6, 0.8]))
    assert (np.diff(t5.gains.mean(1)) > 0).all()
    for t in (t1, t5):
        back = gains.GainTable.from_state(t.state_dict())
        assert np.array_equal(back.apply(chat), t.apply(chat))
        assert np.allclose(t.apply(torch.from_numpy(chat)).numpy(), t.apply(chat), rtol=1e-6)
    res = lambda est: np.sqrt(((est - c) ** 2).sum(1)).mean()  # noqa: E731
    assert res(t5.apply(chat)) < res(t1.apply(chat)) < res(chat)
    with pytest.raises(ValueError, match="gain bins"):
        gains.fit_gains(chat, c, 0)


def test_scheduled_gains_on_sim_frames(calib, noisy_set):
    """Real PWFS frames: the optical gain falls with the RMS, so the fitted gains rise from the first
    bin to the last, and each correction lowers the residual on frames it was not fitted on."""
    frames = np.load(noisy_set / "frames.npy").astype(np.float32)
    c = np.load(noisy_set / "coeffs.npy")
    chat = np.load(noisy_set / "linear_slopes.npy")
    fit, test = slice(0, 400), slice(400, None)
    t1, t5 = gains.fit_gains(chat[fit], c[fit], 1), gains.fit_gains(chat[fit], c[fit], 5)
    lowmodes = slice(0, 10)
    assert t5.gains[-1, lowmodes].mean() > t5.gains[0, lowmodes].mean() * 1.05
    res = lambda est: np.sqrt(((est - c[test]) ** 2).sum(1)).mean()  # noqa: E731
    assert res(t5.apply(chat[test])) < res(t1.apply(chat[test])) < res(chat[test])
    # Torch estimate of the same frames gives the same bins and corrected modes to rounding.
    lin = gains.SlopesLinear(calib.path, c.shape[1])
    est = t5.apply(lin(torch.from_numpy(frames[test]))).numpy()
    assert np.abs(est - t5.apply(chat[test])).max() < 1e-3


def test_flux_axis_shrinks_noisy_gains():
    """Constructed: the same coefficients seen bright (little noise) and faint (much noise); the flux
    axis fits a gain per flux bin, and the faint bin's least-squares gain is the Wiener shrinkage
    var(c) / (var(c) + var(noise)), which one table for both cannot be. Edges are float32 quantiles
    of the slopes scale, bin 0 the brightest (smallest scale)."""
    rng = np.random.default_rng(1)
    n = 8000
    c = rng.normal(size=(n, 3)) * 10.0
    faint = np.arange(n) >= n // 2
    sigma = np.where(faint, 10.0, 1.0)[:, None]                    # noise RMS per mode, nm
    chat = c + rng.normal(size=c.shape) * sigma
    scale = np.where(faint, 4e-3, 1e-3).astype(np.float32) * rng.uniform(0.9, 1.1, n).astype(np.float32)
    t = gains.fit_gains(chat, c, 1, scale, 2)
    assert t.n_flux == 2 and t.flux_edges.dtype == np.float32 and 1e-3 * 1.1 < t.flux_edges[0] < 4e-3 * 0.9
    assert t.gains.shape == (2, 1, 3) and t.edges.shape == (2, 0)
    assert np.allclose(t.gains[0, 0], 100 / 101, atol=0.01) and np.allclose(t.gains[1, 0], 0.5, atol=0.03)
    one = gains.fit_gains(chat, c, 1)
    res = lambda est: np.sqrt(((est - c) ** 2).sum(1)).mean()  # noqa: E731
    assert res(t.apply(chat, scale)) < 0.97 * res(one.apply(chat))
    # Round trip, torch twin, and the scale it needs.
    back = gains.GainTable.from_state(t.state_dict())
    assert np.array_equal(back.apply(chat.astype(np.float32), scale), t.apply(chat.astype(np.float32), scale))
    tt = t.apply(torch.from_numpy(chat.astype(np.float32)), torch.from_numpy(scale)).numpy()
    assert np.allclose(tt, t.apply(chat.astype(np.float32), scale), rtol=1e-6)
    with pytest.raises(ValueError, match="slopes scale"):
        t.apply(chat)
    with pytest.raises(ValueError, match="slopes scale"):
        t.apply(chat, scale.astype(np.float64))
    with pytest.raises(ValueError, match="flux bins"):
        gains.fit_gains(chat, c, 1, np.full(n, 1e-3, np.float32), 2)


def test_weighted_fit_follows_the_weights():
    """Weights pick which frames the least squares serves: frames with weight 0 do not move the gain."""
    rng = np.random.default_rng(2)
    c = rng.normal(size=(4000, 2))
    chat = np.concatenate([c[:2000] * 0.5, c[2000:] * 2.0])      # true gain 2 for the first half, 0.5 after
    w = np.r_[np.ones(2000), np.zeros(2000)]
    assert np.allclose(gains.fit_gains(chat, c, 1, weights=w).gains, 2.0, rtol=1e-6)
    with pytest.raises(ValueError, match="weights"):
        gains.fit_gains(chat, c, 1, weights=-w)


def test_flux_scale_is_the_runtimes():
    """s = RN32(RN32(n_valid) / RN32(valid-pixel sum)): float32 division, as the C slopes path."""
    lin = gains.SlopesLinear.__new__(gains.SlopesLinear)
    lin.n_valid = 2808
    total = torch.tensor([1366004.0, 3.0, 16777217.0], dtype=torch.float64)
    want = np.float32(2808) / total.numpy().astype(np.float32)
    assert np.array_equal(lin.flux_scale(total).numpy(), want) and lin.flux_scale(total).dtype == torch.float32


def two_spectra(n=8000, seed=3):
    """(c, chat, low_order): coefficients of 6 modes at RSS 10-100 nm in two spectral classes, a share
    q = sqrt(RSS of modes 3..5 / RSS) of 0.3 (low-order) or 0.8, the same RSS distribution in both,
    seen through optical gains 0.5 (low-order class) and 0.8: the same RSS needs different gains."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(10, 100, n)
    low_order = np.arange(n) % 2 == 0          # exactly half: the median of q falls between the classes
    q = np.where(low_order, 0.3, 0.8) + rng.uniform(-0.05, 0.05, n)
    unit = lambda x: x / np.sqrt((x ** 2).sum(1, keepdims=True))  # noqa: E731
    c = np.concatenate([unit(rng.normal(size=(n, 3))) * (r * np.sqrt(1 - q ** 2))[:, None],
                        unit(rng.normal(size=(n, 3))) * (r * q)[:, None]], 1)
    chat = c * np.where(low_order, 0.5, 0.8)[:, None] + rng.normal(size=c.shape) * 0.01
    return c, chat, low_order


def test_shape_axis_separates_spectra():
    """The hierarchical fit: the shape edge falls between the classes' q, each shape bin's gains are
    its class's 1 / optical gain in every RSS bin; a table without the shape axis cannot, however
    many RSS bins. With a flux axis every flux bin gets its own shape edges, then RSS bins."""
    c, chat, low_order = two_spectra()
    t = gains.fit_gains(chat, c, 2, n_shape=2, shape_from=3)
    assert t.n_shape == 2 and t.n_flux == 1 and t.shape_from == 3
    assert t.shape_edges.shape == (1,) and t.edges.shape == (2, 1) and t.gains.shape == (2, 2, 6)
    assert 0.4 < t.shape_edges[0] < 0.7 and t.shape_edges.dtype == np.float64
    assert np.allclose(t.gains[0], 2.0, atol=0.01) and np.allclose(t.gains[1], 1.25, atol=0.01)
    res = lambda est: np.sqrt(((est - c) ** 2).sum(1)).mean()  # noqa: E731
    plain = gains.fit_gains(chat, c, 8)
    assert res(t.apply(chat)) < 0.05 * res(plain.apply(chat))
    # Flux x shape x RSS: two flux levels, half of each class at each.
    scale = np.where(np.arange(len(c)) // 2 % 2 == 0, 1e-3, 4e-3).astype(np.float32)
    tf = gains.fit_gains(chat, c, 2, scale, 2, n_shape=2, shape_from=3)
    assert tf.shape_edges.shape == (2, 1) and tf.edges.shape == (2, 2, 1) and tf.gains.shape == (2, 2, 2, 6)
    assert np.all((0.4 < tf.shape_edges) & (tf.shape_edges < 0.7)) and tf.shape_edges[0, 0] != tf.shape_edges[1, 0]
    assert np.allclose(tf.gains[:, 0], 2.0, atol=0.01) and np.allclose(tf.gains[:, 1], 1.25, atol=0.01)
    assert res(tf.apply(chat.astype(np.float32), scale)) < 0.05 * res(plain.apply(chat))


def test_shape_axis_apply_paths_and_state():
    """NumPy and torch select the same cells (float64, hi2 >= q^2 rss2: a zero estimate in the last
    shape bin, a NaN in bin 0); state_dict survives JSON and from_state; an older state without the
    shape keys reads as a table without the axis."""
    import json
    c, chat, _ = two_spectra(4000, 5)
    rng = np.random.default_rng(6)
    scale = rng.uniform(1e-3, 4e-3, len(c)).astype(np.float32)
    chat32 = chat.astype(np.float32)
    for t in (gains.fit_gains(chat, c, 3, n_shape=3, shape_from=3),
              gains.fit_gains(chat, c, 3, scale, 2, n_shape=3, shape_from=2)):
        sc = scale if t.n_flux > 1 else None
        a = t.apply(chat32, sc)
        b = t.apply(torch.from_numpy(chat32), None if sc is None else torch.from_numpy(sc)).numpy()
        assert np.array_equal(a, b)
        fb = np.zeros(len(c), np.int64) if sc is None else gains.bin_index(sc, t.flux_edges)
        sb = t._shape_bin(chat32, fb)
        assert np.array_equal(sb, t._shape_bin(torch.from_numpy(chat32), fb)) and set(sb.tolist()) == {0, 1, 2}
        odd = np.zeros((2, 6), np.float32)
        odd[1, 0] = np.nan
        for x in (odd, torch.from_numpy(odd)):
            assert t._shape_bin(x, np.zeros(2, np.int64)).tolist() == [2, 0]
        state = json.loads(json.dumps(t.state_dict()))
        assert state["shape_from"] == t.shape_from and np.shape(state["shape_edges"]) == t.shape_edges.shape
        back = gains.GainTable.from_state(state)
        assert np.array_equal(back.shape_edges, t.shape_edges) and np.array_equal(back.gains, t.gains)
        assert np.array_equal(back.apply(chat32, sc), a)
    old = gains.fit_gains(chat, c, 3).state_dict()
    assert "shape_edges" not in old and gains.GainTable.from_state(old).n_shape == 1


def test_shape_axis_refusals():
    """One-line ValueErrors: no shape bins, shape_from outside 1..n-1, a cell with too few frames
    (ties at the shape edge), and the configuration's fields."""
    from pwfs_trainer.config import TrainConfig, check_config, load_config
    c, chat, _ = two_spectra(400, 7)
    with pytest.raises(ValueError, match="shape bins"):
        gains.fit_gains(chat, c, 2, n_shape=0)
    for k in (None, 0, 6):
        with pytest.raises(ValueError, match="shape_from"):
            gains.fit_gains(chat, c, 2, n_shape=2, shape_from=k)
    tied = np.concatenate([np.repeat(chat[:1], 18, 0), chat[1:3]])
    with pytest.raises(ValueError, match="shape bin") as e:
        gains.fit_gains(tied, tied, 2, n_shape=2, shape_from=3)
    assert "\n" not in str(e.value)
    for kw, phrase in (({"gain_shape_bins": 0}, "gain_shape_bins"),
                       ({"gain_shape_bins": 2, "gain_shape_from": 0}, "gain_shape_from"),
                       ({"gain_shape_bins": 2, "gain_shape_from": 400}, "gain_shape_from")):
        with pytest.raises(ValueError, match=phrase) as e:
            check_config(TrainConfig(**kw))
        assert "\n" not in str(e.value)
    check_config(TrainConfig(gain_shape_bins=1, gain_shape_from=0))       # no shape axis: from unused
    assert check_config(TrainConfig(n_modes=20, gain_shape_bins=4, gain_shape_from=10)).gain_shape_bins == 4
    with pytest.raises(SystemExit, match="train: --gain_shape_from"):
        load_config("ship", ["--gain_shape_bins=4", "--gain_shape_from=400"])


def write_shape_model(d, n_flux, n_modes=10, shape_from=4):
    """A small residual model (pwfs_codegen's random calibration and network) whose linear base is a
    shape-axis GainTable fitted on its calibration's synthetic frames and written by the trainer's
    export: (model dir, calibration dir, the frames, the table, their (chat, scale))."""
    from pwfs_codegen.golden_vectors import synthetic_frames
    from pwfs_codegen.random_calib import write_calibration
    from pwfs_codegen.random_model import write_model
    from pwfs_formats import load_exported
    from pwfs_formats import write_model as write_exported
    from pwfs_trainer.export import with_linear_base
    d = Path(d)
    write_calibration(str(d / "cal"), 21, n_modes=14, det_px=40, pupil_px=16, offset_px=10)
    write_model(str(d / "m0"), 22, channels=3, blocks=1, kernel=3, n_modes=n_modes, calib=str(d / "cal"),
                linear_base=2, residual=True, flux_bins=max(n_flux, 1))
    valid = np.load(d / "cal" / "valid_pixels.npy")
    frames = synthetic_frames(np.load(d / "cal" / "reference_frame.npy"), 120, 1, 65535, valid)[:120]
    lin = gains.SlopesLinear(d / "cal", n_modes)
    chat, scale = (x.numpy() for x in lin.with_scale(torch.from_numpy(frames.astype(np.float32))))
    truth = chat * np.random.default_rng(8).uniform(0.5, 1.5, chat.shape)
    t = gains.fit_gains(chat, truth, 2, scale if n_flux > 1 else None, n_flux, None, 2, shape_from)
    m, arrays = load_exported(d / "m0")
    m = {k: v for k, v in m.items() if k not in ("linear_base", "cnn_output")}
    tensors = {k: v for k, v in arrays.items() if k != "linear_gains.npy"}
    ck = {"config": {"target": "residual"}, "linear_base": {"n_modes": n_modes, "scheduled": t.state_dict()}}
    m = with_linear_base(m, ck, tensors, n_modes)
    write_exported(str(d / "m"), m, tensors)
    return d / "m", d / "cal", frames, t, (chat, scale)


@pytest.mark.parametrize("n_flux", [1, 2])
def test_export_writes_the_shape_axis(tmp_path, n_flux):
    """export.with_linear_base writes shape_from_mode, shape_edges ([F][S-1] or [S-1]), rss_edges_nm
    one level deeper and gains [F, S, B, n] or [S, B, n]; pwfs_formats reads them back as the table,
    the evaluation's manifest_table rebuilds it, and export.numpy_linear_base selects as it does."""
    from pwfs_evaluation.models import manifest_table
    from pwfs_formats import load_exported, load_model
    from pwfs_trainer.export import numpy_linear_base
    mdir, cal, frames, t, (chat, scale) = write_shape_model(tmp_path, n_flux)
    m, arrays = load_exported(mdir)
    lb = m["linear_base"]
    assert list(lb) == ["reconstructor", "n_modes"] + (["flux_scale_edges"] if n_flux > 1 else []) + \
        ["shape_from_mode", "shape_edges", "rss_edges_nm", "gains"]
    assert lb["shape_from_mode"] == 4 and np.shape(lb["shape_edges"]) == ((2, 1) if n_flux > 1 else (1,))
    assert np.shape(lb["rss_edges_nm"]) == ((2, 2, 1) if n_flux > 1 else (2, 1))
    assert arrays["linear_gains.npy"].shape == ((2, 2, 2, 10) if n_flux > 1 else (2, 2, 10))
    base = load_model(mdir).linear_base
    assert base.n_shape_bins == 2 and base.shape_from == 4 and base.n_flux_bins == n_flux
    assert np.array_equal(np.asarray(base.shape_edges, np.float64), t.shape_edges)
    assert np.array_equal(base.gains, t.gains)
    back = manifest_table(m, arrays)
    sc = scale if n_flux > 1 else None
    assert np.array_equal(back.apply(chat, sc), t.apply(chat, sc))
    cells = t._shape_bin(chat, np.zeros(len(chat), np.int64) if sc is None else gains.bin_index(sc, t.flux_edges))
    assert set(cells.tolist()) == {0, 1}
    nb = numpy_linear_base(mdir, cal, frames)
    assert np.allclose(nb, t.apply(chat, sc), rtol=1e-5, atol=1e-5 * np.abs(nb).max())
