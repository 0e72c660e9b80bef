"""Shared by the codegen tests: generate prefixed models into one folder, compile them and link a C
main against the runtime-only archive (build/lib/libpwfsrec_core.a), as an integrator would."""
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BUILD = os.environ.get("PWFS_BUILD", os.path.join(ROOT, "build"))


def link_models(tmp_path, models, main_c, exe_name, calib=None):
    """models {prefix: model dir}, generated (with calib when given) into tmp_path/gen; main_c (C
    source text) compiled and linked with them: the executable's path."""
    core = os.path.join(BUILD, "lib", "libpwfsrec_core.a")
    if not os.path.isfile(core):
        pytest.fail(f"{core} is missing: run make first")
    gen, objs = tmp_path / "gen", []
    for prefix, m in models.items():
        args = ["generate", "--model", str(m), "--out", str(gen), "--prefix", prefix]
        if calib is not None:
            args += ["--calib", str(calib)]
        r = subprocess.run([sys.executable, "-m", "pwfs_codegen", *args], cwd=ROOT, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        for src in (f"{prefix}.c", f"{prefix}_weights.S"):
            o = tmp_path / (src + ".o")
            subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2",
                            f"-I{ROOT}/runtime_c/include", f"-Wa,-I{gen}", "-c", str(gen / src), "-o", str(o)],
                           check=True)
            objs.append(str(o))
    (tmp_path / "main.c").write_text(main_c)
    exe = tmp_path / exe_name
    subprocess.run(["gcc", "-std=c99", "-D_POSIX_C_SOURCE=200809L", "-Wall", "-Wextra", "-Werror", "-pedantic",
                    f"-I{ROOT}/runtime_c/include", f"-I{gen}", str(tmp_path / "main.c"), *objs,
                    core, "-lm", "-pthread", "-o", str(exe)], check=True)
    return exe
