"""Which models and test sets each figure and table compares, from an Evaluation."""
from .records import mag_key


def _same(a, b):
    return a is not None and b is not None and abs(float(a) - float(b)) < 1e-9


def model_list(E):
    """[(estimator key, CNN)], the main model first."""
    return [("cnn", E.main)] + [("cnn:" + c.label, c) for c in E.compares]


def main_fvalue(E):
    fv = E.main.train_cond.get("fvalue")
    if fv is not None:
        return fv
    fvs = [t.fvalue for t in E.tests if t.fvalue is not None]
    return max(set(fvs), key=fvs.count) if fvs else None


def tests_by_magnitude(E, fvalue=None):
    """{magnitude: TestResult} at the main f-value (the first such test set per magnitude)."""
    fv = main_fvalue(E) if fvalue is None else fvalue
    out = {}
    for t in E.tests:
        if (fv is None or t.fvalue is None or _same(t.fvalue, fv)) and t.magnitude not in out:
            out[t.magnitude] = t
    return dict(sorted(out.items(), key=lambda kv: (kv[0] is None, kv[0] or 0)))


def headline_test(E):
    """The magnitude-8 test set at the main f-value; else the training magnitude's; else the first."""
    by = tests_by_magnitude(E)
    for m in (8.0, E.main.train_cond.get("magnitude")):
        for k, t in by.items():
            if _same(k, m):
                return t
    return next(iter(by.values()), E.tests[0])


def find_test(E, magnitude, fvalue):
    for t in E.tests:
        if _same(t.magnitude, magnitude) and _same(t.fvalue, fvalue):
            return t
    return None


def magnitude_models(E):
    """Models for the residual-vs-RMS figure: the main one and those trained like it but for the
    magnitude (the paper's models trained on magnitude 8 and 9)."""
    m = E.main
    out = []
    for k, c in model_list(E):
        fv_ok = c is m or c.train_cond.get("fvalue") is None or _same(c.train_cond.get("fvalue"), main_fvalue(E))
        if c is m or (fv_ok and c.sample_weights == m.sample_weights
                      and not _same(c.train_cond.get("magnitude"), m.train_cond.get("magnitude"))):
            out.append((k, c))
    return out


def fvalue_groups(E):
    """f-value robustness: models trained at the same magnitude with the same sample weighting (on
    one or several f-values), and the test sets at that magnitude for every f-value there is. []
    when there are not two such test sets."""
    groups = {}
    for k, c in model_list(E):
        mag, fv = c.train_cond.get("magnitude"), c.train_cond.get("fvalue")
        if mag is None or fv is None:
            continue
        groups.setdefault((mag, c.sample_weights), {}).setdefault(fv, (k, c))
    out = []
    for (mag, sw), by_fv in groups.items():
        # Every f-value tested at this magnitude: with models trained on one f-value only, this is
        # still how that model fares on turbulence of other spectral slopes.
        tests = {}
        for t in E.tests:
            if _same(t.magnitude, mag) and t.fvalue is not None:
                tests.setdefault(float(t.fvalue), t)
        if len(tests) >= 2:
            out.append({"magnitude": mag, "sample_weights": sw, "models": by_fv, "tests": tests})
    return out


def ablation_groups(E):
    """Sample-weighting ablation: models trained on the same set (magnitude, f-value, layout) with and
    without sample weights, and the test set of that condition."""
    groups = {}
    for k, c in model_list(E):
        mag, fv = c.train_cond.get("magnitude"), c.train_cond.get("fvalue")
        if mag is None or fv is None:
            continue
        g = groups.setdefault((mag, fv, c.config.get("layout")), {})
        g.setdefault(c.sample_weights, (k, c))
    out = []
    for (mag, fv, layout), g in groups.items():
        t = find_test(E, mag, fv)
        if len(g) == 2 and t is not None:
            out.append({"magnitude": mag, "fvalue": fv, "layout": layout, "on": g[True], "off": g[False], "test": t})
    return out


def model_label(c):
    tc = c.train_cond
    bits = []
    if tc.get("magnitude") is not None:
        bits.append(f"m{mag_key(tc['magnitude'])}")
    if tc.get("fvalue") is not None:
        bits.append(f"p{tc['fvalue']:.1f}")
    if not c.sample_weights:
        bits.append("unweighted")
    return f"{c.label} (trained {' '.join(bits)})" if bits else c.label
