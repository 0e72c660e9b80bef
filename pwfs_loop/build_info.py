"""Writes the sidecar of a runtime shared library (pwfs_loop/loop.mk): what the ctypes binding cannot read
from the binary itself. The pwfsrec_path enum is read from pwfsrec.h as it is when the library is
built (its values are not fixed across versions), and the model's symbol and hashes from the
generated header. Standard library only (it runs before the venv exists).

    python3 pwfs_loop/build_info.py --pwfsrec-h runtime_c/include/pwfsrec.h --model-h GEN/P.h --prefix P --out F.json
"""
import argparse
import json
import os
import re


def path_enum(text):
    """{name: value} of `typedef enum {...} pwfsrec_path;`, names lower-case without the prefix."""
    m = re.search(r"typedef\s+enum\s*\{([^}]*)\}\s*pwfsrec_path\s*;", re.sub(r"/\*.*?\*/|//[^\n]*", "", text, flags=re.S))
    if not m:
        raise SystemExit("build_info: no `typedef enum {...} pwfsrec_path;` in pwfsrec.h")
    out, nxt = {}, 0
    for item in (s.strip() for s in m.group(1).split(",")):
        if not item:
            continue
        name, _, val = (p.strip() for p in item.partition("="))
        if not name.startswith("PWFSREC_PATH_"):
            raise SystemExit(f"build_info: unexpected pwfsrec_path member {name!r}")
        v = int(val, 0) if val else nxt
        out[name[len("PWFSREC_PATH_"):].lower()] = v
        nxt = v + 1
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pwfsrec-h", required=True)
    ap.add_argument("--model-h", required=True)
    ap.add_argument("--prefix", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    paths = path_enum(open(a.pwfsrec_h).read())
    head = open(a.model_h).read()
    def find(pat):
        m = re.search(pat, head)
        return m.group(1) if m else None
    info = {
        "paths": paths,
        "model_symbol": f"{a.prefix}_model",
        "prefix": a.prefix,
        "model_name": find(r"\* model: (\S+), sha256"),
        "model_sha256": find(r"\* model: \S+, sha256 ([0-9a-f]{64})"),
        "calibration_sha256": find(r"\* calibration: sha256 ([0-9a-f]{64})"),
        "build_hash": find(r"\* build hash: ([0-9a-f]{64})"),
        "model_header": os.path.abspath(a.model_h),
    }
    tmp = a.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(info, f, indent=2)
        f.write("\n")
    os.replace(tmp, a.out)


if __name__ == "__main__":
    main()
