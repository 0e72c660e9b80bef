#!/usr/bin/env bash
# `make test-install` (runtime_c/runtime.mk): what an integrator runs on the target machine, on a
# fresh `make install PREFIX=...` whose build tree's golden vectors are already gone. Checks the
# pkg-config files, links the integrator-threads program tests/c/runtime/c99_run_part.c against the
# installed libpwfsrec_c99.a through nothing but pwfsrec-c99.pc, moves the prefix (nothing may
# depend on where it was installed, nor on the source tree: the tools run from /), runs
# `pwfs-golden --installed`, that program on the installed golden vectors (bit-exact on the core
# without the POSIX layer) and the installed pwfs-latency on the installed golden frames, then
# damages the install: a flipped byte in a vector file, a vector file
# removed, vectors of another build, an archive that is not the one the tool was linked from, no
# vectors at all. Each must be refused before any check runs: exit status 2 and one line naming
# what is wrong.
# Usage: [CC=cc] [CFLAGS=...] tests/install_check.sh PREFIX   (absolute; it becomes PREFIX.moved,
# removed when all pass; CC and CFLAGS build the integrator's program, as the runtime's tools are)
set -euo pipefail
prefix=$1
src=$(cd "$(dirname "$0")/.." && pwd)
CC=${CC:-cc}
CFLAGS=${CFLAGS:--std=c99 -D_POSIX_C_SOURCE=200809L -Wall -Wextra -Werror -pedantic -O2 -pthread}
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

# The plain-C99 core: its .pc asks for no -pthread (the archive starts no thread), the installed
# headers compile alone as C99 with its Cflags and no feature-test macro, the archive calls no
# POSIX function (check_c99_core.sh, as `make test-c99-core` runs it on the build tree's core).
pc99() { PKG_CONFIG_LIBDIR=$prefix/lib/pkgconfig pkg-config "$@" pwfsrec-c99; }
pc99 --validate || fail "pkg-config --validate pwfsrec-c99 fails"
[ "$(pc99 --variable=prefix)" = "$prefix" ] || fail "pwfsrec-c99.pc: prefix $(pc99 --variable=prefix), installed in $prefix"
[ "$(echo $(pc99 --cflags))" = "-I$prefix/include" ] || fail "pwfsrec-c99.pc: Cflags '$(pc99 --cflags)'"
[ "$(echo $(pc99 --libs --static))" = "-L$prefix/lib -lpwfsrec_c99 -lm" ] ||
  fail "pwfsrec-c99.pc: static Libs '$(pc99 --libs --static)'"
[ -f "$prefix/lib/libpwfsrec_c99.a" ] || fail "$prefix/lib/libpwfsrec_c99.a: not installed"
model=$(pc99 --variable=model)
[ -n "$model" ] && [ "$model" = "$(pc --variable=model)" ] || fail "pwfsrec-c99.pc: model '$model', pwfsrec.pc's '$(pc --variable=model)'"
if ! CC="$CC" "$src/tests/c/runtime/check_c99_core.sh" "-std=c99 -pedantic -Wall -Wextra -Werror $(pc99 --cflags)" \
    "$prefix/lib/libpwfsrec_c99.a" "$prefix"/include/*.h -- | sed 's/^/install-check: installed: /'; then
  fail "the installed C99 core is not plain C99 (above)"
fi
# The integrator's program with threads of its own: its flags, then nothing but the .pc's.
run_part=$prefix.c99-run-part
# shellcheck disable=SC2086
"$CC" $CFLAGS -I"$src/runtime_c/tools" -DPWFS_MODEL="${model}_model" "$src/tests/c/runtime/c99_run_part.c" \
  "$src/runtime_c/tools/pwfsrec_npy.c" $(pc99 --cflags --libs --static) -o "$run_part" ||
  fail "c99_run_part.c does not link against the installed libpwfsrec_c99.a through pwfsrec-c99.pc"
echo "install-check: pwfsrec-c99.pc $(pc99 --modversion): -I$prefix/include, -L$prefix/lib -lpwfsrec_c99 -lm; c99_run_part.c linked through it"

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

# The C99 core as installed, on the caller's own threads, against the installed vectors (their
# SHA-256 checked by pwfs-golden --installed above).
set +e
out=$(cd / && "$run_part" --dir "$vec" 2>&1)
rc=$?
set -e
[ $rc -eq 0 ] || fail "c99-run-part on the installed libpwfsrec_c99.a: exit $rc: $(printf '%s\n' "$out" | tail -5)"
echo "install-check: installed libpwfsrec_c99.a: $out"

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

rm -rf "$moved" "$backup" "$log" "$run_part"
echo "install-check: the installed libraries proved from their prefix alone; damaged vectors and archive refused"
