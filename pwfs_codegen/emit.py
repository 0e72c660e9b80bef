"""Small C-emitting helpers: identifier checks and exact literals (emlearn-style)."""
import re

import numpy as np

C_KEYWORDS = frozenset("""auto break case char const continue default do double else enum extern float
for goto if inline int long register restrict return short signed sizeof static struct switch typedef
union unsigned void volatile while _Bool _Complex _Imaginary""".split())
_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def check_prefix(prefix):
    if not _IDENT.match(prefix or "") or prefix in C_KEYWORDS or prefix.startswith("pwfsrec"):
        raise ValueError(f"prefix {prefix!r} must be a C identifier, not a keyword, not starting with "
                         f"'pwfsrec' (the runtime's own prefix)")
    if prefix.startswith("_") or len(prefix) > 40:
        raise ValueError(f"prefix {prefix!r} must not start with '_' and be at most 40 characters")
    return prefix


def c_name(s):
    """A layer name as a C identifier fragment: other characters become '_'."""
    out = re.sub(r"[^A-Za-z0-9_]", "_", s)
    if not out or out[0].isdigit():
        out = "l_" + out
    return out


def c_string(s):
    """A C string literal (ASCII printable only; anything else escaped in octal)."""
    parts = []
    for ch in s.encode("utf-8"):
        if ch in (0x22, 0x5C):
            parts.append("\\" + chr(ch))
        elif 0x20 <= ch < 0x7F and ch != 0x3F:          # '?' escaped: no trigraphs
            parts.append(chr(ch))
        else:
            parts.append("\\%03o" % ch)
    return '"' + "".join(parts) + '"'


def float_literal(v):
    """Exact hexadecimal float literal of a float32 value (C99 6.4.4.2)."""
    h = float(v).hex()                       # e.g. 0x1.f400000000000p+9: exact for any float32
    mant, exp = h.split("p")
    if "." in mant:
        mant = mant.rstrip("0").rstrip(".")
    return f"{mant}p{exp}f"


def array_body(a, per_line=8):
    a = np.asarray(a).reshape(-1)
    if a.dtype == np.float32:
        items = [float_literal(v) for v in a.tolist()]
    elif a.dtype == np.uint16:
        items = ["0x%04x" % v for v in a.tolist()]
    elif a.dtype == np.uint32:                # bf16 pairs: hex shows the two halves
        items = ["0x%08xu" % v for v in a.tolist()]
    else:
        items = ["%d" % v for v in a.tolist()]
    lines = [", ".join(items[i:i + per_line]) for i in range(0, len(items), per_line)]
    return ",\n    ".join(lines)
