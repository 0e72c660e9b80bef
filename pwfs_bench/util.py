"""What every part of the bench shares: the repository root, the log line, running a driver (the C
bench binaries, a peer subprocess) and reading the JSON it wrote."""
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def log(msg):
    print(f"bench: {msg}", file=sys.stderr, flush=True)


def run_json(args, env=None, timeout=None):
    t0 = time.time()
    r = subprocess.run([str(a) for a in args], capture_output=True, text=True, env=env, timeout=timeout)
    if r.stderr.strip():
        for ln in r.stderr.strip().splitlines()[-3:]:
            log("  " + ln)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, args[:3]))} ... exited {r.returncode}: {r.stderr.strip()[-500:]}")
    return r.stdout, time.time() - t0


def load_json(path):
    with open(path) as f:
        return json.load(f)
