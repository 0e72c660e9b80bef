#!/bin/sh
# check_c99_core.sh "FLAGS" LIB HEADER... -- SOURCE...
#
# The core of libpwfsrec is plain ISO C99 (runtime_c/runtime.mk, c99_core), so an integrator with
# threads of its own can build it without POSIX:
#  - FLAGS, the flags the core objects are built with, ask for -std=c99 -pedantic -Werror and hold
#    no feature-test macro and no -pthread;
#  - every public HEADER compiles alone with them;
#  - no SOURCE or HEADER reaches a POSIX header or defines a feature-test macro of its own (what
#    the compile alone cannot see: a source that defines _GNU_SOURCE and includes pthread.h builds);
#  - the core library LIB references no POSIX function.
# CC from the environment (default cc). One line per problem on stderr; exit status 1 on any.
set -u
CC=${CC:-cc}
flags=$1
lib=$2
shift 2
headers=""
while [ "$#" -gt 0 ] && [ "$1" != "--" ]; do headers="$headers $1"; shift; done
[ "$#" -gt 0 ] && shift
fail=0
bad() { echo "check_c99_core: $*" >&2; fail=1; }

for f in -std=c99 -pedantic -Werror; do
    case " $flags " in *" $f "*) ;; *) bad "the core's flags lack $f";; esac
done
for f in $flags; do
    case $f in -D_GNU_SOURCE*|-D_POSIX_C_SOURCE*|-D_POSIX_SOURCE*|-D_XOPEN_SOURCE*|-D_DEFAULT_SOURCE*|-D_BSD_SOURCE*|-pthread)
        bad "the core's flags have $f";;
    esac
done

tmp=$(mktemp -d) || exit 1
trap 'rm -rf "$tmp"' EXIT
for h in $headers; do
    printf '#include "%s"\n' "$(basename "$h")" > "$tmp/alone.c"
    # shellcheck disable=SC2086
    $CC $flags -I"$(dirname "$h")" -fsyntax-only "$tmp/alone.c" || bad "$h does not compile alone as C99"
done

POSIX_HEADERS='/(pthread|sched|unistd|semaphore|spawn)\.h$|/sys/(mman|types|resource|syscall|sysinfo|time)\.h$|/bits/(pthreadtypes|cpu-set)\.h$'
FEATURE_MACROS='^#define (_GNU_SOURCE|_POSIX_C_SOURCE|_POSIX_SOURCE|_XOPEN_SOURCE|_DEFAULT_SOURCE|_BSD_SOURCE|_SVID_SOURCE|_REENTRANT) '
for s in "$@" $headers; do
    # shellcheck disable=SC2086
    deps=$($CC $flags -x c -M "$s") || { bad "$s does not preprocess"; continue; }
    hit=$(printf '%s\n' "$deps" | tr ' \\' '\n\n' | grep -E "$POSIX_HEADERS" | head -1)
    [ -z "$hit" ] || bad "$s reaches the POSIX header $hit"
    # shellcheck disable=SC2086
    hit=$($CC $flags -x c -dM -E "$s" | grep -E "$FEATURE_MACROS" | head -1)
    [ -z "$hit" ] || bad "$s defines a feature-test macro: $hit"
done

hit=$(nm -u "$lib" | awk '{print $NF}' | grep -E '^(pthread_|sched_|mlock|munlock|sysconf|mmap|munmap|nanosleep|usleep|clock_gettime|posix_memalign|syscall|getpid|sigaction)' | sort -u | tr '\n' ' ')
[ -z "$hit" ] || bad "$lib references POSIX functions: $hit"
# shellcheck disable=SC2086
n_headers=$(set -- $headers; echo $#)
[ "$fail" = 0 ] && echo "check_c99_core: $# sources and $n_headers headers are plain C99; $(basename "$lib") calls no POSIX function"
exit "$fail"
