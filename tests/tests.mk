# The two test tiers (tests/README.md has what each part checks and costs on 2 cores):
#   make test       what CI runs, ~7 min on 2 idle cores from a clean clone: the build-order check,
#                   the C units and golden sets, pytest (tests marked `slow` skipped), ASan/UBSan,
#                   TSan and valgrind on the simulator and the runtime, the -O0 build, the example
#                   against the installed library, the installed pwfs-golden on its installed
#                   vectors, a 15 s fuzz run.
#   make test-long  on top of it (CI runs it when its time budget allows): the `slow` pytest tests
#                   (the paper's full grid, DDP training) and a longer fuzz run (FUZZ_LONG_SECONDS).
# Every part tests a configuration fixed by the source tree (the Makefile's DEFAULT_MODEL: the
# released model or a seeded random one; the golden sets and smoke runs build their own, each in its
# own directory), never what an earlier `make demo` or `make calibrate` left in $(BUILD).
TEST_PARTS := check-deps-order test-c test-py test-sanitize test-valgrind-sim test-tsan-sim \
  test-runtime-sanitize example test-install test-o0 test-fuzz
LONG_PARTS := test-py-slow test-fuzz-long
.PHONY: test-long test-py-slow test-fuzz-long check-deps-order
test: $(TEST_PARTS)
test-long: $(LONG_PARTS)

# No top-level target can run a compiler, valgrind or python before the step that installs it
# (tests/check_deps_order.sh: `make -n` of each in an empty BUILD, seconds); and the check fails when
# that order is broken (here: without the deps step as every target's prerequisite).
DEPS_ORDER_GOALS := all test test-long demo bench latency generate reproduce reproduce-paper ship-data
check-deps-order: .EXTRA_PREREQS :=
check-deps-order:
	@tests/check_deps_order.sh $(DEPS_ORDER_GOALS)
	@tests/check_deps_order.sh .EXTRA_PREREQS= test 2>&1 | grep -q 'runs a tool before the deps step' || \
	  { echo "check-deps-order: a broken order is not caught" >&2; exit 1; }

# Each tests/c/test_<name>.c becomes build/tests/test_<name>, linked with the simulator library.
C_TEST_SRC := $(wildcard tests/c/test_*.c)
C_TEST_BIN := $(patsubst tests/c/%.c,$(BUILD)/tests/%,$(C_TEST_SRC))

$(BUILD)/tests/test_%: tests/c/test_%.c $(SIM_LIB) $(wildcard sim_ref/src/*.h)
	@mkdir -p $(@D)
	$(CC) $(SIM_CFLAGS) $< -o $@ $(SIM_LIB) $(CMOCKA_LIBS) $(SIM_LIBS)

test-c: $(C_TEST_BIN) $(EXTRA_C_TESTS)
	@set -e; for t in $(C_TEST_BIN) $(EXTRA_C_TESTS); do echo "== $$t"; $$t; done

# The released-model test checks the model the library was built from (RELEASED_MODEL); the codegen
# tests link their own generated models against the runtime-only archive.
test-py: all $(RT_CORE_LIB) $(VENV_STAMP)
	PWFS_RELEASED_MODEL=$(RELEASED_MODEL) $(PY) -m pytest -q tests/python $(PYTEST_ARGS)

# The slow pytest tests only (`-m slow`; the full paper calibration takes ~3 min of it on 2 idle
# cores; PWFS_PAPER_CALIB=dir reuses a default calibration).
test-py-slow: all $(VENV_STAMP)
	$(PY) -m pytest -q --run-slow -m slow tests/python $(PYTEST_ARGS)

FUZZ_LONG_SECONDS ?= 300
test-fuzz-long:
	$(MAKE) --no-print-directory test-fuzz FUZZ_SECONDS=$(FUZZ_LONG_SECONDS)

# Sanitizer tier: the C units and a reduced-grid simulator run, rebuilt with ASan + UBSan in their
# own build tree (so the normal objects are untouched).
SAN_FLAGS := -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer
.PHONY: test-sanitize
test-sanitize:
	$(MAKE) --no-print-directory BUILD=$(BUILD)/asan EXTRA_CFLAGS="$(SAN_FLAGS)" test-c $(BUILD)/asan/bin/pwfs-sim
	ASAN_OPTIONS=detect_leaks=1 tests/sim_smoke.sh $(BUILD)/asan/bin/pwfs-sim $(BUILD)/asan/smoke

# Valgrind tier for the simulator: the same reduced-grid CLI run under memcheck (~30 s).
.PHONY: test-valgrind-sim test-tsan-sim
test-valgrind-sim: $(SIM_BIN)
	tests/sim_smoke.sh "valgrind -q --error-exitcode=99 --leak-check=full --errors-for-leak-kinds=definite $(abspath $(SIM_BIN))" $(BUILD)/valgrind-smoke

# TSan tier for the simulator's worker threads (clang). OpenBLAS stays single-threaded: its own thread
# pool synchronises in ways TSan cannot see and would be reported as races.
test-tsan-sim:
	$(MAKE) --no-print-directory BUILD=$(BUILD)/tsan-sim CC=clang EXTRA_CFLAGS="-fsanitize=thread -fno-omit-frame-pointer" $(BUILD)/tsan-sim/bin/pwfs-sim
	CALIB_THREADS=1 OPENBLAS_NUM_THREADS=1 TSAN_OPTIONS="halt_on_error=1" tests/sim_smoke.sh $(BUILD)/tsan-sim/bin/pwfs-sim $(BUILD)/tsan-sim/smoke
