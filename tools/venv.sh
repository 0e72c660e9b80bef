#!/usr/bin/env bash
# Prints the path of the project venv, creating it first when missing.
# Keyed by the hash of requirements.txt so every clone on this machine shares one install;
# a half-finished install (no .complete marker) is wiped and redone.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
req="$root/requirements.txt"
hash=$(sha256sum "$req" | cut -c1-16)
base="${PWFS_VENV_ROOT:-$HOME/.cache/pwfs-rec}"
venv="$base/venv-$hash"
if [ ! -f "$venv/.complete" ]; then
  mkdir -p "$base"
  exec 9>"$base/.lock"
  flock 9
  if [ ! -f "$venv/.complete" ]; then
    echo "venv: installing pinned requirements into $venv (first run on this machine; PyTorch is large)" >&2
    rm -rf "$venv"
    python3 -m venv "$venv" >&2
    "$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$req" >&2
    touch "$venv/.complete"
  fi
fi
echo "$venv"
