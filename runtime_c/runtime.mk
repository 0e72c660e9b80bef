# runtime_c: libpwfsrec (runtime + the generated model), headers, pkg-config, the CLI and the golden
# harness. Kernels come in pairs (_ref portable C99, _avx512 intrinsics) linked into one library
# and chosen at run time (pwfsrec_cpu_has_avx512), so tests compare them inside one binary.
RT_LIB := $(BUILD)/lib/libpwfsrec.a
RT_CORE_LIB := $(BUILD)/lib/libpwfsrec_core.a
RT_INC_DIR := $(BUILD)/include
RT_PC := $(BUILD)/lib/pkgconfig/pwfsrec.pc
RT_VERSION := 0.1.0
RT_HEADERS := $(wildcard runtime_c/include/*.h)
RT_SRC := $(wildcard runtime_c/src/*.c) $(wildcard runtime_c/kernels/*.c)
RT_OBJ := $(patsubst runtime_c/%.c,$(BUILD)/obj/runtime/%.o,$(RT_SRC))
# -ffp-contract=off: no compiler-made FMAs (clang contracts a*b+c by default); the arithmetic is
# exactly the explicit fmaf calls (docs/arithmetic.md). Never -ffast-math.
RT_CFLAGS := $(CFLAGS_BASE) -ffp-contract=off -fno-strict-aliasing -pthread -Iruntime_c/include -Iruntime_c/kernels
RT_AVX512_FLAGS := -O3 -mavx512f -mavx512bw -mavx512vl -mfma
RT_LIBS := -lm -pthread
GEN_OBJ := $(BUILD)/obj/generated/$(GEN_PREFIX).o $(BUILD)/obj/generated/$(GEN_PREFIX)_weights.o
PREFIX ?= /usr/local

all: $(RT_LIB) $(RT_PC) $(BUILD)/bin/pwfs-reconstruct $(BUILD)/bin/pwfs-golden

$(BUILD)/obj/runtime/%_avx512.o: runtime_c/%_avx512.c $(RT_HEADERS) $(wildcard runtime_c/kernels/*.h)
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) $(RT_AVX512_FLAGS) -c $< -o $@
$(BUILD)/obj/runtime/%.o: runtime_c/%.c $(RT_HEADERS) $(wildcard runtime_c/kernels/*.h runtime_c/src/*.h)
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) -c $< -o $@

$(BUILD)/obj/generated/%.o: $(GEN_DIR)/%.c $(GEN_STAMP) $(RT_HEADERS)
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) -I$(GEN_DIR) -c $< -o $@
$(BUILD)/obj/generated/%_weights.o: $(GEN_DIR)/%_weights.S $(GEN_STAMP)
	@mkdir -p $(@D)
	$(CC) -c -Wa,-I$(GEN_DIR) $< -o $@

$(RT_CORE_LIB): $(RT_OBJ)
	@mkdir -p $(@D)
	rm -f $@ && ar rcs $@ $^
$(RT_LIB): $(RT_OBJ) $(GEN_OBJ) $(RT_HEADERS) $(GEN_STAMP)
	@mkdir -p $(@D) $(RT_INC_DIR)
	cp $(RT_HEADERS) $(GEN_DIR)/$(GEN_PREFIX).h $(RT_INC_DIR)/
	rm -f $@ && ar rcs $@ $(RT_OBJ) $(GEN_OBJ)

$(RT_PC): runtime_c/pwfsrec.pc.in runtime_c/runtime.mk
	@mkdir -p $(@D)
	sed -e 's|@PREFIX@|$(abspath $(BUILD))|' -e 's|@VERSION@|$(RT_VERSION)|' -e 's|@MODEL@|$(GEN_PREFIX)|' $< > $@

# Tools (not part of the library; they may allocate): the CLI and the golden harness.
RT_TOOL_SRC := runtime_c/tools/npy_io.c
$(BUILD)/bin/pwfs-reconstruct: runtime_c/tools/pwfs_reconstruct.c $(RT_TOOL_SRC) runtime_c/tools/npy_io.h $(RT_LIB)
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) -Iruntime_c/tools -I$(RT_INC_DIR) -DPWFS_MODEL=$(GEN_PREFIX)_model $< $(RT_TOOL_SRC) -o $@ $(RT_LIB) $(RT_LIBS)
$(BUILD)/bin/pwfs-golden: tests/c/golden/pwfs_golden.c $(RT_TOOL_SRC) runtime_c/tools/npy_io.h $(RT_LIB)
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) -Iruntime_c/tools -I$(RT_INC_DIR) -DPWFS_MODEL=$(GEN_PREFIX)_model $< $(RT_TOOL_SRC) -o $@ $(RT_LIB) $(CMOCKA_LIBS) $(RT_LIBS)

.PHONY: install
install: $(RT_LIB) $(BUILD)/bin/pwfs-reconstruct $(BUILD)/bin/pwfs-golden
	install -d $(DESTDIR)$(PREFIX)/lib/pkgconfig $(DESTDIR)$(PREFIX)/include $(DESTDIR)$(PREFIX)/bin
	install -m 644 $(RT_LIB) $(DESTDIR)$(PREFIX)/lib/
	install -m 644 $(RT_INC_DIR)/*.h $(DESTDIR)$(PREFIX)/include/
	install -m 755 $(BUILD)/bin/pwfs-reconstruct $(BUILD)/bin/pwfs-golden $(DESTDIR)$(PREFIX)/bin/
	sed -e 's|@PREFIX@|$(PREFIX)|' -e 's|@VERSION@|$(RT_VERSION)|' -e 's|@MODEL@|$(GEN_PREFIX)|' runtime_c/pwfsrec.pc.in > $(DESTDIR)$(PREFIX)/lib/pkgconfig/pwfsrec.pc

