"""Each conv is computed only on its support, the pixels the model's output depends on
(docs/arithmetic.md section 4). The support is checked three independent ways: the generator's
emitted tile tables (decoded from the generated C), the golden model's own dilation, and, on a tiny
model, the set of pixels whose perturbation changes the output (a dense forward with no support in
it) or, on the paper geometry, an explicit loop over the gathered pixels. Then the computed share:
below the whole image, at least the pupil, and the whole image when a linear reads the tensor
flattened. The tiles: each starts at the first support pixel the earlier ones leave uncovered,
their masks are disjoint, never more of them than on the earlier fixed grid, and on the paper
CNN their lanes are at most 1.10 x the support's pixels. The C build of the tiny models runs through pwfs-golden (every kernel variant, 1 and 2
threads, the support contract per conv kernel)."""
import json
import os
import re
import subprocess

import numpy as np
import pytest

from pwfs_codegen.generate import generate
from pwfs_codegen.golden import Golden, conv2d_chain, linear_chain, relu
from pwfs_codegen.golden_vectors import write_vectors
from pwfs_codegen.random_model import write_model

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CORE = os.path.join(os.environ.get("PWFS_BUILD", os.path.join(ROOT, "build")), "lib", "libpwfsrec_core.a")
H, W = 11, 13                     # not square, so a transposed index shows


def _write_tiny(d, convs, head, seed=0):
    """A hand-made model on an H x W frame: convs = [(cout, kernel, relu)], head = 'gather' (a few
    pixels of both channels of the last conv) or 'flatten' (a linear over the whole tensor). All
    weights positive, so every perturbation of an influencing pixel moves the output."""
    rng = np.random.default_rng(seed)
    os.makedirs(d, exist_ok=True)
    layers, cin = [], 1
    for i, (cout, k, r) in enumerate(convs):
        n = f"conv{i + 1}"
        np.save(os.path.join(d, f"{n}.weight.npy"), rng.uniform(0.1, 1.0, (cout, cin, k, k)).astype(np.float32))
        np.save(os.path.join(d, f"{n}.bias.npy"), rng.uniform(0.0, 0.1, cout).astype(np.float32))
        layers.append({"name": n, "type": "conv2d", "in_channels": cin, "out_channels": cout, "kernel": k,
                       "padding": (k - 1) // 2, "weight": f"{n}.weight.npy", "bias": f"{n}.bias.npy"})
        if r:
            layers.append({"name": f"relu{i + 1}", "type": "relu"})
        cin = cout
    if head == "gather":
        # channel 0 at (1, 2) and (9, 11), channel 1 at (5, 6): the support is their union
        idx = np.array([1 * W + 2, 9 * W + 11, H * W + 5 * W + 6], np.int32)
        np.save(os.path.join(d, "mask.npy"), idx)
        layers.append({"name": "mask", "type": "pupil_gather", "indices": "mask.npy"})
        n_in = idx.size
    else:
        n_in = cin * H * W
    np.save(os.path.join(d, "fc.weight.npy"), rng.uniform(0.1, 1.0, (3, n_in)).astype(np.float32))
    layers.append({"name": "fc", "type": "linear", "in_features": n_in, "out_features": 3,
                   "weight": "fc.weight.npy", "bias": None})
    np.save(os.path.join(d, "reference_frame.npy"), rng.uniform(0.5, 1.5, (H, W)).astype(np.float32))
    with open(os.path.join(d, "manifest.json"), "w") as f:
        json.dump({"format": "pwfs-model", "version": 1, "name": f"tiny_{head}",
                   "input": {"layout": "full", "channels": 1, "height": H, "width": W},
                   "preprocess": {"scale": 1000.0, "reference_frame": "reference_frame.npy"},
                   "layers": layers, "n_modes": 3}, f)
    return d


MIXED = [(2, 3, True), (3, 5, True), (2, 1, False), (2, 3, False)]    # pads 1, 2, 0, 1


def _dense_forward(model_dir, t, start=0, taps=None):
    """The plain forward from layer `start` on, every pixel of every conv computed (no support
    anywhere); taps[i] = the tensor after layer i."""
    m = json.load(open(os.path.join(model_dir, "manifest.json")))
    ld = lambda n: np.load(os.path.join(model_dir, n))  # noqa: E731
    for i, L in enumerate(m["layers"]):
        if i < start:
            continue
        if L["type"] == "conv2d":
            t = conv2d_chain(t, ld(L["weight"]), ld(L["bias"]), L["padding"])
        elif L["type"] == "relu":
            t = relu(t)
        elif L["type"] == "pupil_gather":
            t = t.reshape(t.shape[0], -1)[:, ld(L["indices"]).astype(np.int64)]
        else:
            t = linear_chain(ld(L["weight"]), t.reshape(t.shape[0], -1))
        if taps is not None:
            taps[i] = t
    return t


def _tables(gen_dir, prefix):
    """{conv name: (support bool [h, w] decoded from the emitted tile tables, n_tiles, offsets,
    geometry)} from the generated C source. Checks on the way what the runtime relies on: every
    tile starts on a real pixel (so its lanes and taps stay in the plane) and past the previous
    tile's 16 lanes (so no pixel is written twice), and mask bits name real pixels only."""
    c = open(os.path.join(gen_dir, f"{prefix}.c")).read()
    out = {}
    for m in re.finditer(r'\.name = "(\w+)", [^\n]*\n\s*\.u\.conv = \{\n\s*\.geom = \{ (\d+), (\d+), (\d+), (\d+), (\d+), (\d+) \}', c):
        name, (_, h, w, halo, rs, ps) = m.group(1), map(int, m.groups()[1:])
        arrays = {}
        for kind, ctype in (("offset", "int32_t"), ("mask", "uint16_t")):
            a = re.search(rf"static const {ctype} {prefix}_{name}_tile_{kind}\[(\d+)\][^=]*= \{{(.*?)\}};", c, re.S)
            if a is None:
                break
            arrays[kind] = np.array([int(v, 0) for v in a.group(2).replace("\n", " ").split(",")])
            assert arrays[kind].size == int(a.group(1))
        if len(arrays) < 2:
            continue                                # not a conv
        offs, masks = arrays["offset"], arrays["mask"]
        assert offs.size == masks.size and np.all(masks != 0) and np.all(np.diff(offs) >= 16)
        first, last = halo * rs + halo, (halo + h - 1) * rs + halo + w - 1
        assert np.all((offs >= first) & (offs <= last)), f"{name}: a tile starting off the image"
        assert offs.max() + 16 + (halo * rs + halo) <= ps, f"{name}: a tile's taps past the plane"
        q = (offs[:, None] + np.arange(16)[None, :])[((masks[:, None] >> np.arange(16)) & 1) == 1]
        y, x = q // rs - halo, q % rs - halo
        assert np.all((y >= 0) & (y < h) & (x >= 0) & (x < w)), f"{name}: a mask bit on the halo"
        sup = np.zeros((h, w), bool)
        sup[y, x] = True
        assert sup.sum() == q.size                  # no pixel listed twice
        out[name] = (sup, int(offs.size), offs, {"h": h, "w": w, "halo": halo, "rs": rs})
    return out


def _greedy_offsets(sup, geo):
    """The tile rule by a plain loop over the flat plane: a tile starts at each support pixel that
    no earlier tile's 16 lanes cover."""
    offs, end = [], -1
    for y in range(geo["h"]):
        for x in range(geo["w"]):
            q = (y + geo["halo"]) * geo["rs"] + x + geo["halo"]
            if sup[y, x] and q >= end:
                offs.append(q)
                end = q + 16
    return np.array(offs)


def _grid_tiles(sup, geo):
    """How many tiles of the fixed grid (first real pixel + 16 t) hold a support pixel: the
    earlier tiling, which the minimum cover must never exceed."""
    first = geo["halo"] * geo["rs"] + geo["halo"]
    ys, xs = np.nonzero(sup)
    return np.unique(((ys + geo["halo"]) * geo["rs"] + xs + geo["halo"] - first) // 16).size


def _generated(model_dir, out, prefix):
    generate(str(model_dir), None, str(out), prefix=prefix)
    return _tables(str(out), prefix)


def _conv_layers(model_dir):
    m = json.load(open(os.path.join(model_dir, "manifest.json")))
    return [(i, L) for i, L in enumerate(m["layers"]) if L["type"] == "conv2d"]


def test_support_is_what_the_output_depends_on(tmp_path):
    """Perturb each pixel (all channels) of each conv's output in a dense forward: the output moves
    exactly at the support the generator emitted and the golden model computes."""
    d = _write_tiny(tmp_path / "m", MIXED, "gather")
    tables = _generated(d, tmp_path / "g", "tg")
    golden = Golden(str(d)).supports()
    x = np.random.default_rng(1).uniform(0.5, 1.0, (1, 1, H, W)).astype(np.float32)
    taps = {}
    base = _dense_forward(d, x, taps=taps)
    types = [L["type"] for L in json.load(open(d / "manifest.json"))["layers"]]
    for li, L in _conv_layers(d):
        out = li + 1 if types[li + 1] == "relu" else li          # the conv's output, its ReLU applied
        batch = np.repeat(taps[out], H * W, axis=0)
        for p in range(H * W):
            batch[p, :, p // W, p % W] += np.float32(10.0)
        moved = (_dense_forward(d, batch, out + 1) != base).any(axis=1).reshape(H, W)
        assert 0 < moved.sum() < H * W, (L["name"], moved.sum())
        assert np.array_equal(golden[li], moved), f"{L['name']}: golden support != perturbation set"
        assert np.array_equal(tables[L["name"]][0], moved), f"{L['name']}: emitted tiles != perturbation set"


def test_golden_outputs_equal_the_dense_forward(tmp_path):
    """Zeroing outside the supports (golden) changes no bit of the modes."""
    d = _write_tiny(tmp_path / "m", MIXED, "gather", seed=3)
    g = Golden(str(d))
    frames = np.random.default_rng(2).poisson(300, (4, H, W)).astype(np.uint16)
    y, st = g.cnn(frames)
    x, _ = g.preprocess(frames, g.cnn_scale, g.ref_cnn)
    dense = _dense_forward(d, x.reshape(-1, 1, H, W))
    assert all(s == "OK" for s in st)
    assert np.array_equal(y.view(np.uint32), dense.view(np.uint32))
    t, _ = g.cnn(frames, upto=1)                    # conv1's output: zero outside its support
    assert np.all(t[:, :, ~g.supports()[0]] == 0) and np.any(t != 0)


def _loop_supports(indices, h, w, pads):
    """The supports by explicit loops: the gathered pixels, then each earlier conv's set is every
    in-image pixel within the next conv's padding of one in the later set."""
    s = {(int(i) % (h * w)) // w * 10000 + (int(i) % (h * w)) % w for i in indices}
    sets = [s]
    for p in reversed(pads[1:]):
        nxt = set()
        for v in s:
            y, x = divmod(v, 10000)
            for yy in range(max(0, y - p), min(h, y + p + 1)):
                for xx in range(max(0, x - p), min(w, x + p + 1)):
                    nxt.add(yy * 10000 + xx)
        s = nxt
        sets.append(s)
    out = []
    for s in reversed(sets):
        m = np.zeros((h, w), bool)
        for v in s:
            m[divmod(v, 10000)] = True
        out.append(m)
    return out


@pytest.mark.parametrize("layout", ["full", "quadrants"])
def test_paper_cnn_computes_less_than_the_image_and_at_least_the_pupil(tmp_path, layout):
    d = tmp_path / "m"
    write_model(str(d), 5, layout=layout, n_modes=8)           # the paper's shape: 3 x 16-channel 5x5 + proj
    tables = _generated(d, tmp_path / "g", "tp")
    golden = Golden(str(d)).supports()
    convs = _conv_layers(d)
    m = json.load(open(d / "manifest.json"))
    h, w = m["input"]["height"], m["input"]["width"]
    idx = np.load(d / "mask_indices.npy")
    n_pupil = np.unique(idx % (h * w)).size
    loops = _loop_supports(idx, h, w, [L["padding"] for _, L in convs])
    counts, lanes = [], []
    for k, (li, L) in enumerate(convs):
        sup, n_tiles, offs, geo = tables[L["name"]]
        assert np.array_equal(sup, loops[k]), f"{L['name']}: emitted tiles != the loop over the gathered pixels"
        assert np.array_equal(golden[li], loops[k]), f"{L['name']}: golden support != the loop"
        # each tile starts at the first support pixel the tiles before it leave uncovered (so each
        # row's run of support pixels from its first pixel on), and never more tiles than the grid
        assert np.array_equal(offs, _greedy_offsets(loops[k], geo)), f"{L['name']}: not the greedy cover"
        n_grid = _grid_tiles(loops[k], geo)
        assert n_tiles <= n_grid, (L["name"], n_tiles, n_grid)
        counts.append(int(sup.sum()))
        lanes.append(16 * n_tiles)
        print(f"{layout} {L['name']}: support {sup.sum()} of {h * w} pixels ({100 * sup.mean():.1f} %), "
              f"{n_tiles} tiles = {16 * n_tiles / sup.sum():.3f} x its pixels in lanes (grid: {n_grid} tiles, "
              f"{16 * n_grid / sup.sum():.3f} x); pupil {100 * n_pupil / (h * w):.1f} %")
    assert counts[-1] == n_pupil                               # the last conv: the pupil itself
    assert all(n_pupil <= c < h * w for c in counts), counts
    assert all(a > b for a, b in zip(counts, counts[1:])), counts    # growing towards the input
    # lanes computed over support pixels, all convs together (the grid gave 1.21 to 1.22) and each
    assert sum(lanes) <= 1.10 * sum(counts), (lanes, counts)
    assert all(a <= 1.20 * c for a, c in zip(lanes, counts)), (lanes, counts)


def test_linear_on_the_flattened_tensor_keeps_the_whole_image(tmp_path):
    d = _write_tiny(tmp_path / "m", MIXED, "flatten")
    tables = _generated(d, tmp_path / "g", "tf")
    golden = Golden(str(d)).supports()
    for li, L in _conv_layers(d):
        sup, n_tiles, offs, geo = tables[L["name"]]
        assert sup.all() and golden[li].all(), L["name"]
        rs, halo = geo["rs"], geo["halo"]
        # W = 13 < 16 < row_stride: one tile per row from its first pixel (the grid took 12)
        assert np.array_equal(offs, (halo + np.arange(H)) * rs + halo), L["name"]


@pytest.mark.parametrize("head", ["gather", "flatten"])
def test_c_build_of_a_mixed_padding_model_is_bit_exact(tmp_path, head):
    """pwfs-golden linked against the tiny model: modes bit-exact with the golden model for every
    kernel variant and thread count, every layer equal across variants, the support contract."""
    if not os.path.isfile(CORE):
        pytest.fail(f"{CORE} is missing: run make first")
    d = _write_tiny(tmp_path / "m", MIXED, head, seed=4)
    gen, prefix = tmp_path / "g", f"t_{head}"
    generate(str(d), None, str(gen), prefix=prefix)
    write_vectors(str(d), None, str(tmp_path / "v"), prefix=prefix, n_frames=3, log=lambda *a: None)
    cflags = ["-std=c99", "-D_POSIX_C_SOURCE=200809L", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2",
              "-ffp-contract=off", "-fno-strict-aliasing", "-pthread", f"-I{ROOT}/runtime_c/include"]
    objs = []
    for src in (f"{prefix}.c", f"{prefix}_weights.S"):
        o = tmp_path / (src + ".o")
        subprocess.run(["gcc", *cflags, f"-Wa,-I{gen}", "-c", str(gen / src), "-o", str(o)], check=True)
        objs.append(str(o))
    exe = tmp_path / "pwfs-golden"
    subprocess.run(["gcc", *cflags, f"-I{ROOT}/runtime_c/tools", f"-DPWFS_MODEL={prefix}_model",
                    f"{ROOT}/tests/c/golden/pwfs_golden.c", f"{ROOT}/runtime_c/tools/pwfsrec_npy.c", f"{ROOT}/runtime_c/tools/pwfsrec_sha256.c", *objs, CORE,
                    "-lcmocka", "-lm", "-pthread", "-o", str(exe)], check=True)
    r = subprocess.run([str(exe), "--dir", str(tmp_path / "v")], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    assert "nothing else written" in r.stdout + r.stderr
