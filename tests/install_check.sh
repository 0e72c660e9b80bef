#!/usr/bin/env bash
# `make test-install` (runtime_c/runtime.mk): what an integrator runs on the target machine, on a
# fresh `make install PREFIX=...` whose build tree's golden vectors are already gone. Checks the
# pkg-config file, moves the prefix (nothing may depend on where it was installed, nor on the source
# tree: the tools run from /), runs `pwfs-golden --installed` and the installed pwfs-latency on the
# installed golden frames, then damages the install: a flipped byte in a vector file, a vector file
# removed, vectors of another build, an archive that is not the one the tool was linked from, no
# vectors at all. Each must be refused before any check runs: exit status 2 and one line naming
# what is wrong.
# Usage: tests/install_check.sh PREFIX   (absolute; it becomes PREFIX.moved, removed when all pass)
set -euo pipefail
prefix=$1
fail() { echo "install-check: $*" >&2; exit 1; }

# The .pc: valid, pointing at this prefix, its archive and headers there. (The install linked
# pwfs-golden with nothing but its `--cflags --libs --static`.)
pc() { PKG_CONFIG_LIBDIR=$prefix/lib/pkgconfig pkg-config "$@" pwfsrec; }
pc --validate || fail "pkg-config --validate pwfsrec fails"
[ "$(pc --variable=prefix)" = "$prefix" ] || fail "pwfsrec.pc: prefix $(pc --variable=prefix), installed in $prefix"
[ "$(echo $(pc --cflags))" = "-I$prefix/include" ] || fail "pwfsrec.pc: Cflags '$(pc --cflags)'"
[ "$(echo $(pc --libs --static))" = "-L$prefix/lib -lpwfsrec -lm -pthread" ] ||
  fail "pwfsrec.pc: static Libs '$(pc --libs --static)'"
for f in lib/libpwfsrec.a include/pwfsrec.h include/pwfsrec_model.h include/pwfsrec_kernels.h; do
  [ -f "$prefix/$f" ] || fail "$prefix/$f: not installed"
done
echo "install-check: pwfsrec.pc $(pc --modversion): -I$prefix/include, -L$prefix/lib -lpwfsrec -lm -pthread"

moved=$prefix.moved
rm -rf "$moved"
mv "$prefix" "$moved"
golden=$moved/bin/pwfs-golden
vectors=("$moved"/share/pwfsrec/golden/*)
[ ${#vectors[@]} -eq 1 ] && [ -f "${vectors[0]}/manifest.txt" ] ||
  fail "$moved/share/pwfsrec/golden: not one folder of vectors with a manifest.txt"
vec=${vectors[0]}

log=$moved.log
set +e
(cd / && "$golden" --installed) > "$log" 2>&1
rc=$?
set -e
[ $rc -eq 0 ] || { tail -20 "$log" >&2; fail "pwfs-golden --installed: exit $rc (full output: $log)"; }
verdict=$(tail -1 "$log")
case $verdict in "pwfs-golden: PASS: "*) ;; *) fail "the last line is not the PASS verdict: $verdict" ;; esac
echo "install-check: $verdict"

# pwfs-golden proves bits only: a latency flag is an unknown option like any other.
set +e
out=$(cd / && "$golden" --installed --latency-frames 10 2>&1)
rc=$?
set -e
[ $rc -eq 2 ] && [ "$(printf '%s\n' "$out" | wc -l)" -eq 1 ] && printf '%s\n' "$out" | grep -q 'unknown option --latency-frames' ||
  fail "pwfs-golden --latency-frames: exit $rc, '$out' (not the one-line unknown-option error)"

# The installed pwfs-latency, from the installed archive, on the installed frames: one line per
# path, kernel variant and thread count; no time is judged here.
set +e
out=$(cd / && "$moved/bin/pwfs-latency" --frames "$vec/frames_u16.npy" --calls 50 --warmup 5 2>&1)
rc=$?
set -e
[ $rc -eq 0 ] || fail "pwfs-latency: exit $rc: $out"
n=$(printf '%s\n' "$out" | grep -c '^  latency .* p99.9 .* (50 calls)$' || true)
[ "$n" -ge 2 ] || fail "pwfs-latency: $n latency lines, not one per kernel variant and thread count: $out"
echo "install-check: pwfs-latency: $n lines (path x kernels x threads), e.g. $(printf '%s\n' "$out" | grep -m1 '^  latency' | sed 's/^ *//')"

# $1: what was done to the install, $2: what the one line must say (an extended regex)
refused() {
  local out rc
  set +e
  out=$(cd / && "$golden" --installed 2>&1)
  rc=$?
  set -e
  [ $rc -eq 2 ] || fail "$1: exit $rc, not 2; output: $out"
  [ "$(printf '%s\n' "$out" | wc -l)" -eq 1 ] || fail "$1: not one line: $out"
  printf '%s\n' "$out" | grep -qE "$2" || fail "$1: '$out' does not say /$2/"
  echo "install-check: $1: refused"
}
backup=$moved.vectors
cp -a "$vec" "$backup"
restore() { rm -rf "$vec" && cp -a "$backup" "$vec"; }

f=$vec/frames_u16.npy
off=$(( $(stat -c %s "$f") / 2 ))
byte=$(od -An -tu1 -j "$off" -N 1 "$f" | tr -d ' ')
printf "$(printf '\\%03o' $(( byte ^ 0xff )))" | dd of="$f" bs=1 seek="$off" conv=notrunc status=none
! cmp -s "$f" "$backup/frames_u16.npy" || fail "the byte flip changed nothing"
refused "one byte of frames_u16.npy flipped" "frames_u16\.npy: corrupted vector file"
restore

last=$(awk '$1 == "file" { f = $3 } END { print f }' "$vec/manifest.txt")
rm "$vec/$last"
refused "$last removed" "$last: missing \(.*manifest\.txt lists it\)"
restore

sed -i "s/^build_hash .*/build_hash $(printf '%064d' 0)/" "$vec/manifest.txt"
refused "vectors of another build" "lists vectors for build 0{64}, but this binary links model"
restore

cp -a "$moved/lib/libpwfsrec.a" "$backup.a"
printf '\n' >> "$moved/lib/libpwfsrec.a"
refused "libpwfsrec.a changed after the install" "libpwfsrec\.a is not the archive this pwfs-golden was linked from"
mv "$backup.a" "$moved/lib/libpwfsrec.a"

rm -rf "$vec"
refused "the vectors removed" "no golden vectors for model"

rm -rf "$moved" "$backup" "$log"
echo "install-check: the installed library proved from its prefix alone; damaged vectors and archive refused"
