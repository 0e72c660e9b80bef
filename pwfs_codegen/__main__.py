"""python -m pwfs_codegen generate --model DIR [--calib DIR] --out DIR [--prefix P] [--storage fp32|fp16|bf16]
[--saturation-adu N] [--conv-precision fp32|bf16] [--gate-rss-nm LO[,HI]]: writes the generated C for one model (see pwfs_codegen/README.md)."""
import argparse
import sys

from .generate import generate
from .manifest import InputError


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pwfs_codegen")
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="model (+ calibration) -> C99 sources")
    g.add_argument("--model", required=True, help="exported model directory (docs/model-format.md)")
    g.add_argument("--calib", help="calibration directory: adds the slopes and full-frame paths")
    g.add_argument("--out", required=True)
    g.add_argument("--prefix", default="pwfsnet", help="prefix of every generated symbol (two models, one binary)")
    g.add_argument("--storage", default="fp32", choices=["fp32", "fp16", "bf16"],
                   help="storage of linear and reconstructor matrices (exactly widened to fp32)")
    g.add_argument("--saturation-adu", type=int, default=65535)
    g.add_argument("--conv-precision", default="fp32", choices=["fp32", "bf16"],
                   help="bf16: the convs after the first read bf16 tensors with bf16 weights "
                        "(docs/arithmetic.md section 4b)")
    g.add_argument("--gate-rss-nm", help="LO[,HI] nm: add the hybrid_gated path, the slopes estimate while "
                   "its RSS is below LO, the hybrid's above HI, a blend between (docs/arithmetic.md section 6b)")
    a = ap.parse_args(argv)
    try:
        r = generate(a.model, a.calib, a.out, a.prefix, a.storage, a.saturation_adu, a.conv_precision,
                     a.gate_rss_nm)
    except (InputError, ValueError) as e:
        print(f"codegen: {e}", file=sys.stderr)
        return 2
    print(f"codegen: {a.out}: {', '.join(r['files'])} (model sha256 {r['model_sha256'][:16]}, "
          f"workspace {r['workspace_bytes']} B, blob {r['blob_bytes']} B, rewrote {len(r['written'])})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
