# Test tiers. `make test` = unit tests (CMocka) + integration tests (pytest), a few minutes on 2 cores.
# Each tests/c/test_<name>.c becomes build/tests/test_<name>, linked with the simulator library.
C_TEST_SRC := $(wildcard tests/c/test_*.c)
C_TEST_BIN := $(patsubst tests/c/%.c,$(BUILD)/tests/%,$(C_TEST_SRC))

$(BUILD)/tests/test_%: tests/c/test_%.c $(SIM_LIB) $(wildcard sim_ref/src/*.h)
	@mkdir -p $(@D)
	$(CC) $(SIM_CFLAGS) $< -o $@ $(SIM_LIB) $(CMOCKA_LIBS) $(SIM_LIBS)

test-c: $(C_TEST_BIN) $(EXTRA_C_TESTS)
	@set -e; for t in $(C_TEST_BIN) $(EXTRA_C_TESTS); do echo "== $$t"; $$t; done

test-py: all $(VENV_STAMP)
	$(PY) -m pytest -q tests/python $(PYTEST_ARGS)

test: test-c test-py

# Sanitizer tier: the C units and a reduced-grid simulator run, rebuilt with ASan + UBSan in their
# own build tree (so the normal objects are untouched). Part of `make test`.
SAN_FLAGS := -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer
.PHONY: test-sanitize
test-sanitize:
	$(MAKE) --no-print-directory BUILD=$(BUILD)/asan EXTRA_CFLAGS="$(SAN_FLAGS)" test-c $(BUILD)/asan/bin/pwfs-sim
	ASAN_OPTIONS=detect_leaks=1 tests/sim_smoke.sh $(BUILD)/asan/bin/pwfs-sim $(BUILD)/asan/smoke

test: test-sanitize

# Valgrind tier for the simulator: the same reduced-grid CLI run under memcheck (~30 s).
.PHONY: test-valgrind-sim test-tsan-sim
test: test-valgrind-sim test-tsan-sim
test-valgrind-sim: $(SIM_BIN)
	tests/sim_smoke.sh "valgrind -q --error-exitcode=99 --leak-check=full --errors-for-leak-kinds=definite $(abspath $(SIM_BIN))" $(BUILD)/valgrind-smoke

# TSan tier for the simulator's worker threads (clang). OpenBLAS stays single-threaded: its own thread
# pool synchronises in ways TSan cannot see and would be reported as races.
test-tsan-sim:
	$(MAKE) --no-print-directory BUILD=$(BUILD)/tsan-sim CC=clang EXTRA_CFLAGS="-fsanitize=thread -fno-omit-frame-pointer" $(BUILD)/tsan-sim/bin/pwfs-sim
	CALIB_THREADS=1 OPENBLAS_NUM_THREADS=1 TSAN_OPTIONS="halt_on_error=1" tests/sim_smoke.sh $(BUILD)/tsan-sim/bin/pwfs-sim $(BUILD)/tsan-sim/smoke
