#!/usr/bin/env bash
# Proves, without building or installing anything, that no top-level target can run a tool before the
# step that installs it. For each goal: `make -n --trace` in an empty temporary BUILD (so no stamp
# exists, as on a fresh machine), then, in the order make would run the recipes:
#   - the Debian packages step ($(BUILD)/.deps-ok) comes before the first command that runs cc, gcc,
#     clang, valgrind, pkg-config or python;
#   - every python run through a venv ("$(cat DIR/venv-path)/bin/python") comes after the recipe that
#     writes that DIR/venv-path, and no bare python runs outside those two steps.
# Usage: tests/check_deps_order.sh GOAL...   (make variables may be passed as NAME=VALUE before them)
set -euo pipefail
cd "$(dirname "$0")/.."
vars=() goals=()
for a in "$@"; do case $a in *=*) vars+=("$a") ;; *) goals+=("$a") ;; esac; done
tmp=$(mktemp -d /tmp/check-deps-order.XXXXXX)
trap 'rm -rf "$tmp"' EXIT
status=0
for goal in "${goals[@]}"; do
  out=$tmp/$goal.txt
  # -k: go on past what -n cannot know. A recipe that -n does not run leaves its products absent, so
  # a sub-make that needs them (`make demo` trains, then makes the library from the trained model in
  # a sub-make) stops with "No rule to make target" on a path in the temporary BUILD: only that is
  # tolerated; any other error fails the check.
  if ! env -u MAKEFLAGS -u MFLAGS -u MAKELEVEL ${MAKE:-make} -n -k --trace --no-print-directory \
      "${vars[@]}" BUILD="$tmp/build" "$goal" > "$out" 2>&1; then
    other=$(grep -F '***' "$out" | grep -v -e "No rule to make target '$tmp/build/" -e '\] Error [0-9]' || true)
    if [ -n "$other" ] || ! grep -q -F "No rule to make target '$tmp/build/" "$out"; then
      echo "check-deps-order: \`make -n $goal\` failed:" >&2; grep -F '***' "$out" | head -5 >&2; status=1; continue
    fi
  fi
  awk -v goal="$goal" '
    function fail(msg) { printf "check-deps-order: make %s: line %d: %s\n    %s\n", goal, NR, msg, $0 > "/dev/stderr"; bad = 1; exit 1 }
    # A trace line names the target whose recipe follows.
    /^[^ ]+:[0-9]+: (update target|target) \047/ {
      t = $0; sub(/^[^\047]*\047/, "", t); sub(/\047.*/, "", t); target = t
      if (target ~ /\/\.deps-ok$/) deps = 1
      if (target ~ /\/venv-path$/) venv[target] = 1
      next
    }
    target ~ /\/\.deps-ok$/ || target ~ /\/venv-path$/ { next }  # the install steps themselves
    /^(\S*\/)?make / { next }  # a sub-make: its own recipes follow, traced the same way
    /^(printf|echo) / && !/ \| |&&/ { next }  # writes text (a wrapper script), runs nothing
    {
      line = $0
      if (match(line, /(^|[^A-Za-z0-9_.=\/-])(cc|gcc|clang|valgrind|pkg-config)([^A-Za-z0-9_.-]|$)/) && !deps)
        fail("runs a tool before the deps step (target " target ")")
      while (match(line, /\$\(cat [^)]*\/venv-path\)\/bin\/python/)) {
        p = substr(line, RSTART + 6, RLENGTH - 6 - length(")/bin/python"))
        if (!deps) fail("runs python before the deps step (target " target ")")
        if (!(p in venv)) fail("runs python before " p " is written (target " target ")")
        line = substr(line, RSTART + RLENGTH)
      }
      if (line ~ /\/bin\/python[0-9.]*([ \t"]|$)/ || line ~ /(^|[;&|(`][ \t]*)python[0-9.]*([ \t]|$)/)
        fail("runs a python outside the venv (target " target ")")
      tools++
    }
    END { if (!bad && !deps) { printf "check-deps-order: make %s never runs the deps step\n", goal > "/dev/stderr"; exit 1 } }
  ' "$out" || status=1
done
[ $status = 0 ] && echo "check-deps-order: ${goals[*]}: the deps and venv steps come first"
exit $status
