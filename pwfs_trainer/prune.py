"""Narrows an exported model to fewer filters per conv block: the warm start of a smaller, faster
network (structured filter pruning, Li et al. 2017, "Pruning filters for efficient ConvNets").

    python -m pwfs_trainer.prune --model DIR --channels C --out DIR

Each hidden conv keeps its C filters of largest importance, the next conv the matching input
channels; the first conv's inputs, the projection's single output, the pupil gather, the linear
layer and the linear base are kept as they are. Importance of filter j of conv i is
|W_i[j]|_1 * |W_{i+1}[:, j]|_1: what the filter takes in times what the next layer takes from it
(a ReLU network can move scale between the two, so either norm alone can rank a filter by an
arbitrary factor). The narrowed model computes another function: it is a start for training
(`python -m pwfs_trainer.train ... --channels=C --init_from=OUT`), not a reconstructor, and its
manifest says so (provenance.pruned_from).
"""
import argparse
import copy
import sys

import numpy as np

from pwfs_formats import FormatError, load_exported, model_hash, write_model


def importance(w_in, w_next):
    """(cout,) scores of conv weights w_in (cout, cin, k, k) read by w_next (c2, cout, k, k)."""
    a = np.abs(np.asarray(w_in, np.float64)).sum(axis=(1, 2, 3))
    b = np.abs(np.asarray(w_next, np.float64)).sum(axis=(0, 2, 3))
    return a * b


def prune_model(model_dir, channels, out_dir):
    """Writes the narrowed model to out_dir; returns {conv name: kept filter indices (sorted)}.
    ValueError (one line) for a model that is not a chain of convs or a width it cannot take."""
    manifest, arrays = load_exported(model_dir)
    convs = [layer for layer in manifest["layers"] if layer["type"] == "conv2d"]
    if len(convs) < 2:
        raise ValueError(f"{model_dir}: {len(convs)} conv layers; pruning needs hidden convs (>= 2)")
    widths = {int(c["out_channels"]) for c in convs[:-1]}
    if channels < 1 or any(channels > w for w in widths):
        raise ValueError(f"--channels must be in 1..{min(widths)} (the model's hidden width), not {channels}")
    out = copy.deepcopy(manifest)
    tensors = dict(arrays)
    kept, keep_in = {}, None
    out_convs = [layer for layer in out["layers"] if layer["type"] == "conv2d"]
    for i, (src, dst) in enumerate(zip(convs, out_convs)):
        w, b = np.asarray(arrays[src["weight"]]), np.asarray(arrays[src["bias"]])
        if keep_in is not None:
            w = w[:, keep_in]
        if i < len(convs) - 1:
            score = importance(w, arrays[convs[i + 1]["weight"]])
            keep = np.sort(np.argsort(-score, kind="stable")[:channels])
            w, b = w[keep], b[keep]
            kept[src["name"]] = keep.tolist()
            keep_in = keep
        tensors[src["weight"]] = np.ascontiguousarray(w, np.float32)
        tensors[src["bias"]] = np.ascontiguousarray(b, np.float32)
        dst["in_channels"], dst["out_channels"] = int(w.shape[1]), int(w.shape[0])
    out["name"] = f"{manifest['name']}_c{channels}"
    out.setdefault("provenance", {})["pruned_from"] = {
        "name": manifest["name"], "model_sha256": model_hash(model_dir), "channels": channels,
        "kept": kept, "rule": "L1(filter) * L1(next layer's taps on it)"}
    write_model(out_dir, out, tensors)
    return kept


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pwfs_trainer.prune", description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, help="exported model directory")
    ap.add_argument("--channels", type=int, required=True, help="filters per hidden conv to keep")
    ap.add_argument("--out", required=True, help="directory for the narrowed model")
    args = ap.parse_args(argv)
    try:
        kept = prune_model(args.model, args.channels, args.out)
    except (ValueError, FormatError, OSError) as e:
        print(f"prune: {e}", file=sys.stderr)
        return 1
    for name, k in kept.items():
        print(f"{name}: kept {k}")
    print(f"prune: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
