# runtime_c: libpwfsrec (runtime + the generated model), headers, pkg-config, the CLI, the golden
# harness and the latency tool. Kernels come in sets (_ref portable C99, _avx2 and _avx512
# intrinsics) linked into one library and chosen at run time (pwfsrec_cpu_has_avx512 / _avx2), so
# tests compare them inside one binary.
RT_LIB := $(BUILD)/lib/libpwfsrec.a
RT_CORE_LIB := $(BUILD)/lib/libpwfsrec_core.a
RT_C99_LIB := $(BUILD)/lib/libpwfsrec_c99.a
RT_C99_CORE_LIB := $(BUILD)/lib/libpwfsrec_c99_core.a
RT_INC_DIR := $(BUILD)/include
RT_PC := $(BUILD)/lib/pkgconfig/pwfsrec.pc
RT_C99_PC := $(BUILD)/lib/pkgconfig/pwfsrec-c99.pc
RT_VERSION := 0.1.0
RT_HEADERS := $(wildcard runtime_c/include/*.h)
# The core (plain C99) and its platform layer: the POSIX one (worker thread, pinning, mlockall) in
# libpwfsrec.a and libpwfsrec_core.a, or none in libpwfsrec_c99.a and libpwfsrec_c99_core.a
# (src/pwfsrec_platform.h). The _core archives hold no model (the tests link prefixed ones); the
# others the generated default model, so either installed archive is all an integrator links.
RT_POSIX_SRC := runtime_c/src/pwfsrec_posix.c
RT_NO_POSIX_SRC := runtime_c/src/pwfsrec_no_posix.c
RT_CORE_SRC := $(filter-out $(RT_POSIX_SRC) $(RT_NO_POSIX_SRC),$(wildcard runtime_c/src/*.c)) $(wildcard runtime_c/kernels/*.c)
RT_SRC := $(RT_CORE_SRC) $(RT_POSIX_SRC)
RT_CORE_OBJ := $(patsubst runtime_c/%.c,$(BUILD)/obj/runtime/%.o,$(RT_CORE_SRC))
RT_OBJ := $(patsubst runtime_c/%.c,$(BUILD)/obj/runtime/%.o,$(RT_SRC))
RT_C99_OBJ := $(RT_CORE_OBJ) $(patsubst runtime_c/%.c,$(BUILD)/obj/runtime/%.o,$(RT_NO_POSIX_SRC))
# -ffp-contract=off: no compiler-made FMAs (clang contracts a*b+c by default); the arithmetic is
# exactly the explicit fmaf calls (docs/arithmetic.md). Never -ffast-math.
RT_BASE_CFLAGS := $(CFLAGS_BASE) -ffp-contract=off -fno-strict-aliasing -pthread
RT_CFLAGS := $(RT_BASE_CFLAGS) -Iruntime_c/include -Iruntime_c/kernels
# The core and the generated models: the same without the feature-test macro and -pthread, so that
# they build as ISO C99 alone (checked by tests/c/runtime/check_c99_core.sh); only the POSIX layer
# and the tools get RT_CFLAGS.
RT_CORE_CFLAGS := $(filter-out -D_POSIX_C_SOURCE=% -pthread,$(RT_CFLAGS))
# The SIMD kernels' own optimisation level (after OPT on their command line); `make test-o0` sets
# it to -O0 with OPT=-O0 to check that optimisation changes no bit.
RT_SIMD_OPT ?= -O3
RT_AVX512_FLAGS := $(RT_SIMD_OPT) -mavx512f -mavx512bw -mavx512vl -mfma
RT_AVX2_FLAGS := $(RT_SIMD_OPT) -mavx2 -mfma -mf16c
RT_AVX512BF16_FLAGS := $(RT_AVX512_FLAGS) -mavx512bf16
# The flags of runtime source $(1), the one definition for every build of it (the archives here and
# pwfs_loop/loop.mk's PIC objects of libpwfsrec.so), so that no build compiles another code from it:
# RT_CFLAGS for the POSIX layer alone, RT_CORE_CFLAGS for the rest, and an ISA's flags on its
# kernels' files only. RT_MODEL_CFLAGS: a generated model's (plain C99 like the core).
rt_src_cflags = $(if $(filter $(RT_POSIX_SRC),$(1)),$(RT_CFLAGS),$(RT_CORE_CFLAGS))$(if $(filter %_avx512.c,$(1)), $(RT_AVX512_FLAGS))$(if $(filter %_avx512bf16.c,$(1)), $(RT_AVX512BF16_FLAGS))$(if $(filter %_avx2.c,$(1)), $(RT_AVX2_FLAGS))
RT_MODEL_CFLAGS = $(RT_CORE_CFLAGS)
RT_SRC_DEPS = $(RT_HEADERS) $(wildcard runtime_c/kernels/*.h runtime_c/src/*.h)
RT_LIBS := -lm -pthread
GEN_OBJ := $(BUILD)/obj/generated/$(GEN_PREFIX).o $(BUILD)/obj/generated/$(GEN_PREFIX)_weights.o
PREFIX ?= /usr/local

all: $(RT_LIB) $(RT_C99_LIB) $(RT_C99_CORE_LIB) $(RT_PC) $(RT_C99_PC) $(BUILD)/bin/pwfs-reconstruct $(BUILD)/bin/pwfs-golden $(BUILD)/bin/pwfs-latency

$(BUILD)/obj/runtime/%.o: runtime_c/%.c $(RT_SRC_DEPS)
	@mkdir -p $(@D)
	$(CC) $(call rt_src_cflags,$<) -c $< -o $@

$(BUILD)/obj/generated/%.o: $(GEN_DIR)/%.c $(GEN_STAMP) $(RT_HEADERS)
	@mkdir -p $(@D)
	$(CC) $(RT_MODEL_CFLAGS) -I$(GEN_DIR) -c $< -o $@
$(BUILD)/obj/generated/%_weights.o: $(GEN_DIR)/%_weights.S $(GEN_STAMP)
	@mkdir -p $(@D)
	$(CC) -c -Wa,-I$(GEN_DIR) $< -o $@

$(RT_CORE_LIB): $(RT_OBJ)
	@mkdir -p $(@D)
	rm -f $@ && ar rcs $@ $^
$(RT_C99_CORE_LIB): $(RT_C99_OBJ)
	@mkdir -p $(@D)
	rm -f $@ && ar rcs $@ $^
$(RT_C99_LIB): $(RT_C99_OBJ) $(GEN_OBJ)
	@mkdir -p $(@D)
	rm -f $@ && ar rcs $@ $^
$(RT_LIB): $(RT_OBJ) $(GEN_OBJ) $(RT_HEADERS) $(GEN_STAMP)
	@mkdir -p $(@D) $(RT_INC_DIR)
	cp $(RT_HEADERS) $(GEN_DIR)/$(GEN_PREFIX).h $(RT_INC_DIR)/
	rm -f $@ && ar rcs $@ $(RT_OBJ) $(GEN_OBJ)

# pwfsrec.pc (libpwfsrec.a) and pwfsrec-c99.pc (libpwfsrec_c99.a), for the build tree here and for
# PREFIX in `make install`.
RT_PC_SED = sed -e 's|@PREFIX@|$(1)|' -e 's|@VERSION@|$(RT_VERSION)|' -e 's|@MODEL@|$(GEN_PREFIX)|'
$(BUILD)/lib/pkgconfig/%.pc: runtime_c/%.pc.in runtime_c/runtime.mk
	@mkdir -p $(@D)
	$(call RT_PC_SED,$(abspath $(BUILD))) $< > $@

# Tools (not part of the library; they may allocate): the CLI, the golden harness (bits only) and
# the latency tool (timing only).
RT_TOOL_SRC := runtime_c/tools/pwfsrec_npy.c
GOLDEN_SRC := tests/c/golden/pwfs_golden.c $(RT_TOOL_SRC) runtime_c/tools/pwfsrec_sha256.c
GOLDEN_DEPS := $(GOLDEN_SRC) runtime_c/tools/pwfsrec_npy.h runtime_c/tools/pwfsrec_sha256.h
LATENCY_SRC := runtime_c/tools/pwfs_latency.c $(RT_TOOL_SRC)
LATENCY_DEPS := $(LATENCY_SRC) runtime_c/tools/pwfsrec_npy.h
$(BUILD)/bin/pwfs-reconstruct: runtime_c/tools/pwfs_reconstruct.c $(RT_TOOL_SRC) runtime_c/tools/pwfsrec_npy.h $(RT_LIB)
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) -Iruntime_c/tools -I$(RT_INC_DIR) -DPWFS_MODEL=$(GEN_PREFIX)_model $< $(RT_TOOL_SRC) -o $@ $(RT_LIB) $(RT_LIBS)
$(BUILD)/bin/pwfs-golden: $(GOLDEN_DEPS) $(RT_LIB)
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) -Iruntime_c/tools -I$(RT_INC_DIR) -DPWFS_MODEL=$(GEN_PREFIX)_model $(GOLDEN_SRC) -o $@ $(RT_LIB) $(CMOCKA_LIBS) $(RT_LIBS)
$(BUILD)/bin/pwfs-latency: $(LATENCY_DEPS) $(RT_LIB)
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) -Iruntime_c/tools -I$(RT_INC_DIR) -DPWFS_MODEL=$(GEN_PREFIX)_model $(LATENCY_SRC) -o $@ $(RT_LIB) $(RT_LIBS)


# ---- Kernel unit tests (tests/c/runtime/test_*.c, CMocka, against the core library) ---------------
RT_UNIT_SRC := $(wildcard tests/c/runtime/test_*.c)
RT_UNIT_BIN := $(patsubst tests/c/runtime/%.c,$(BUILD)/tests/runtime_%,$(RT_UNIT_SRC))
$(BUILD)/tests/runtime_%: tests/c/runtime/%.c $(RT_CORE_LIB) $(RT_HEADERS)
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) $< -o $@ $(RT_CORE_LIB) $(CMOCKA_LIBS) $(RT_LIBS)
EXTRA_C_TESTS += $(RT_UNIT_BIN)

# ---- Golden-vector test sets (part of `make test` through EXTRA_C_TESTS) --------------------------
# Each set: a seeded random calibration and model, generated with its own prefix (g_<set>), its own
# pwfs-golden linked against it (and a pwfs-latency, for the timing smoke runs below), and golden
# vectors from the NumPy model. Small sets cover the variants (layouts, kernel sizes, channel groups
# 16/8/4/2/1, fp32/fp16/bf16 storage, biases, fp32/bf16 convolutions); `paper` is the default model
# of `make generate` at full size (only outside the sanitizer tier).
GOLDEN_ROOT := $(BUILD)/golden
# $(1) set name, $(2) random_calib args, $(3) random_model args, $(4) storage, $(5) synthetic frames,
# $(6) conv precision (fp32 | bf16: the convs after the first in bf16, docs/arithmetic.md section 4b),
# $(7) extra generator options given to both the generator and the golden model (--gate-rss-nm LO,HI)
define GOLDEN_SET
$(GOLDEN_ROOT)/$(1)/calib/metadata.json: pwfs_codegen/random_calib.py pwfs_codegen/synthetic.py | $(VENV_STAMP)
	$$(PY) -m pwfs_codegen.random_calib --out $$(@D) $(2) > /dev/null
$(GOLDEN_ROOT)/$(1)/model/manifest.json: pwfs_codegen/random_model.py pwfs_codegen/synthetic.py $(GOLDEN_ROOT)/$(1)/calib/metadata.json
	$$(PY) -m pwfs_codegen.random_model --out $$(@D) --calib $(GOLDEN_ROOT)/$(1)/calib $(3) > /dev/null
$(GOLDEN_ROOT)/$(1)/gen/.stamp: $(CODEGEN_SRC) $(GOLDEN_ROOT)/$(1)/model/manifest.json
	$$(PY) -m pwfs_codegen generate --model $(GOLDEN_ROOT)/$(1)/model --calib $(GOLDEN_ROOT)/$(1)/calib --out $$(@D) --prefix g_$(1) --storage $(4) --conv-precision $(6) $(7) > /dev/null
	@touch $$@
$(GOLDEN_ROOT)/$(1)/obj/model.o: $(GOLDEN_ROOT)/$(1)/gen/.stamp $(RT_HEADERS)
	@mkdir -p $$(@D)
	$(CC) $(RT_MODEL_CFLAGS) -I$(GOLDEN_ROOT)/$(1)/gen -c $(GOLDEN_ROOT)/$(1)/gen/g_$(1).c -o $$@
$(GOLDEN_ROOT)/$(1)/obj/weights.o: $(GOLDEN_ROOT)/$(1)/gen/.stamp
	@mkdir -p $$(@D)
	$(CC) -c -Wa,-I$(GOLDEN_ROOT)/$(1)/gen $(GOLDEN_ROOT)/$(1)/gen/g_$(1)_weights.S -o $$@
$(GOLDEN_ROOT)/$(1)/vectors/build_hash.txt: $(GOLDEN_ROOT)/$(1)/gen/.stamp pwfs_codegen/golden.py pwfs_codegen/fma.py pwfs_codegen/golden_vectors.py
	$$(PY) -m pwfs_codegen.golden_vectors --model $(GOLDEN_ROOT)/$(1)/model --calib $(GOLDEN_ROOT)/$(1)/calib --out $$(@D) --storage $(4) --conv-precision $(6) --prefix g_$(1) --frames $(5) $(7) > /dev/null
$(GOLDEN_ROOT)/$(1)/pwfs-golden: $(GOLDEN_DEPS) $(RT_CORE_LIB) $(GOLDEN_ROOT)/$(1)/obj/model.o $(GOLDEN_ROOT)/$(1)/obj/weights.o
	$(CC) $(RT_CFLAGS) -Iruntime_c/tools -DPWFS_MODEL=g_$(1)_model $(GOLDEN_SRC) $(GOLDEN_ROOT)/$(1)/obj/model.o $(GOLDEN_ROOT)/$(1)/obj/weights.o -o $$@ $(RT_CORE_LIB) $(CMOCKA_LIBS) $(RT_LIBS)
$(GOLDEN_ROOT)/$(1)/pwfs-latency: $(LATENCY_DEPS) $(RT_CORE_LIB) $(GOLDEN_ROOT)/$(1)/obj/model.o $(GOLDEN_ROOT)/$(1)/obj/weights.o
	$(CC) $(RT_CFLAGS) -Iruntime_c/tools -DPWFS_MODEL=g_$(1)_model $(LATENCY_SRC) $(GOLDEN_ROOT)/$(1)/obj/model.o $(GOLDEN_ROOT)/$(1)/obj/weights.o -o $$@ $(RT_CORE_LIB) $(RT_LIBS)
$(BUILD)/tests/golden_$(1): $(GOLDEN_ROOT)/$(1)/pwfs-golden $(GOLDEN_ROOT)/$(1)/vectors/build_hash.txt
	@mkdir -p $$(@D)
	printf '#!/bin/sh\n# generated by runtime_c/runtime.mk: golden set $(1)\nexec %s --dir %s "$$$$@"\n' $(abspath $(GOLDEN_ROOT)/$(1)/pwfs-golden) $(abspath $(GOLDEN_ROOT)/$(1)/vectors) > $$@
	chmod +x $$@
GOLDEN_TESTS += $(BUILD)/tests/golden_$(1)
endef
SMALL_CALIB := --detector-px 40 --pupil-px 16 --offset-px 10 --n-modes 30
$(eval $(call GOLDEN_SET,small,--seed 3 $(SMALL_CALIB),--seed 4 --channels 4 --blocks 2 --kernel 3 --n-modes 20,fp32,6,fp32))
# quad and hyb have input.flux_channel (a flux plane after the frame's 4 and 1 planes; their golden
# frames put it below, near and at its cap), as the default model (models/hybrid_quadrant_shape) does; small and f16 have none
$(eval $(call GOLDEN_SET,quad,--seed 5 --detector-px 48 --pupil-px 18 --offset-px 12 --n-modes 40,--seed 6 --layout quadrants --channels 13 --blocks 2 --kernel 5 --n-modes 24 --bias-linear --proj-relu --flux-channel,bf16,6,fp32))
$(eval $(call GOLDEN_SET,f16,--seed 7 $(SMALL_CALIB),--seed 8 --channels 16 --blocks 1 --kernel 7 --n-modes 33,fp16,4,fp32))
# slopes_gc, hybrid and hybrid_gated: a gain-scheduled linear base (5 gain tables), a residual
# network, and a gate whose thresholds put the golden frames' slopes estimates (RSS 1.0-737 nm) on
# both ends and in the blend (hyb_bf16 too); hflux has thresholds per flux bin, switches and blends
GATE_HYB := --gate-rss-nm 2,8
GATE_HFLUX := --gate-rss-nm 3:5,9:6:4,8
$(eval $(call GOLDEN_SET,hyb,--seed 9 $(SMALL_CALIB),--seed 10 --channels 4 --blocks 2 --kernel 3 --n-modes 20 --linear-base 5 --residual --flux-channel,fp32,6,fp32,$(GATE_HYB)))
# gain tables by flux too (linear_base.flux_scale_edges): 4 flux bins x 3 RSS bins, a residual network
# with a flux plane; 12 synthetic frames (the edges are placed on them: --edge-frames) so that every
# flux bin holds golden frames, one exactly on a flux edge, and each of them several RSS bins
$(eval $(call GOLDEN_SET,hflux,--seed 11 $(SMALL_CALIB),--seed 12 --channels 4 --blocks 2 --kernel 3 --n-modes 20 --linear-base 3 --flux-bins 4 --edge-frames 12 --residual --flux-channel,fp32,12,fp32,$(GATE_HFLUX)))
# a shape axis too (linear_base.shape_from_mode, shape_edges): hflux's recipe with 3 shape bins split
# at mode 8, 4 flux x 3 shape x 3 RSS bins; 48 synthetic frames so that every one of the 36 tables
# holds golden frames, one frame exactly on a shape edge (hi2 == RN32(q^2 * rss2))
$(eval $(call GOLDEN_SET,hshape,--seed 11 $(SMALL_CALIB),--seed 12 --channels 4 --blocks 2 --kernel 3 --n-modes 20 --linear-base 3 --flux-bins 4 --shape-bins 3 --shape-from 8 --edge-frames 48 --residual --flux-channel,fp32,48,fp32,$(GATE_HFLUX)))
# bf16 convolutions: quad_bf16 is shaped like quad (13 channels, odd: the pair planes' +0 padding
# half and the +0 weight channel; channel groups 8,4,1; 5x5; bf16 storage), hyb_bf16 like hyb (4
# channels, 3x3, a residual network on the gain-scheduled base); both keep conv1's fp32 chain and
# run two bf16 convs, the last storing F32 for the gather
$(eval $(call GOLDEN_SET,quad_bf16,--seed 13 --detector-px 48 --pupil-px 18 --offset-px 12 --n-modes 40,--seed 14 --layout quadrants --channels 13 --blocks 2 --kernel 5 --n-modes 24 --bias-linear --proj-relu --flux-channel,bf16,6,bf16))
$(eval $(call GOLDEN_SET,hyb_bf16,--seed 15 $(SMALL_CALIB),--seed 16 --channels 4 --blocks 2 --kernel 3 --n-modes 20 --linear-base 5 --residual --flux-channel,fp32,6,bf16,$(GATE_HYB)))
EXTRA_C_TESTS += $(GOLDEN_TESTS)
# pwfs-latency's smoke run: every path, kernel variant and thread count of the small set, on its
# golden frames, a few hundred calls (so also under ASan/UBSan in test-sanitize); no time is judged.
$(BUILD)/tests/latency_small: $(GOLDEN_ROOT)/small/pwfs-latency $(GOLDEN_ROOT)/small/vectors/build_hash.txt
	@mkdir -p $(@D)
	printf '#!/bin/sh\n# generated by runtime_c/runtime.mk: pwfs-latency on the small set\nexec %s --frames %s --calls 100 --warmup 10 --kernels all "$$@"\n' $(abspath $<) $(abspath $(GOLDEN_ROOT)/small/vectors/frames_u16.npy) > $@
	chmod +x $@
EXTRA_C_TESTS += $(BUILD)/tests/latency_small

# ---- The core as plain C99, without the POSIX layer (part of `make test` through EXTRA_C_TESTS) ---
# check_c99_core.sh: the core's flags are strict C99 with no feature-test macro, every public header
# compiles alone with them, no core source, header or generated model reaches a POSIX header, and
# libpwfsrec_c99_core.a calls no POSIX function. Then c99-run-part, linked against that library and
# the small set's model alone, runs its golden frames through pwfsrec_run_part on two threads of its
# own. (`make test-install` links it against the installed libpwfsrec_c99.a and its own model.)
C99_DIR := $(BUILD)/c99
$(C99_DIR)/check.ok: tests/c/runtime/check_c99_core.sh $(RT_C99_CORE_LIB) $(RT_CORE_SRC) $(RT_HEADERS) $(wildcard runtime_c/src/*.h runtime_c/kernels/*.h) $(GOLDEN_ROOT)/small/gen/.stamp
	@mkdir -p $(@D)
	CC="$(CC)" tests/c/runtime/check_c99_core.sh "$(RT_CORE_CFLAGS) -I$(GOLDEN_ROOT)/small/gen" $(RT_C99_CORE_LIB) $(RT_HEADERS) -- $(RT_CORE_SRC) $(RT_NO_POSIX_SRC) $(GOLDEN_ROOT)/small/gen/g_small.c
	@touch $@
$(C99_DIR)/c99-run-part: tests/c/runtime/c99_run_part.c $(RT_TOOL_SRC) runtime_c/tools/pwfsrec_npy.h $(RT_C99_CORE_LIB) $(GOLDEN_ROOT)/small/obj/model.o $(GOLDEN_ROOT)/small/obj/weights.o $(C99_DIR)/check.ok
	$(CC) $(RT_CFLAGS) -Iruntime_c/tools -DPWFS_MODEL=g_small_model $< $(RT_TOOL_SRC) $(GOLDEN_ROOT)/small/obj/model.o $(GOLDEN_ROOT)/small/obj/weights.o -o $@ $(RT_C99_CORE_LIB) $(RT_LIBS)
$(BUILD)/tests/c99_core: $(C99_DIR)/c99-run-part $(GOLDEN_ROOT)/small/vectors/build_hash.txt
	@mkdir -p $(@D)
	printf '#!/bin/sh\n# generated by runtime_c/runtime.mk: the plain-C99 core with caller threads\nexec %s --dir %s "$$@"\n' $(abspath $<) $(abspath $(GOLDEN_ROOT)/small/vectors) > $@
	chmod +x $@
EXTRA_C_TESTS += $(BUILD)/tests/c99_core
.PHONY: test-c99-core
test-c99-core: $(BUILD)/tests/c99_core
	$<

# The paper-size check: the default generated model (build/bin/pwfs-golden), few frames (a test
# only outside the sanitizer tier; its vectors are also what `make install` installs).
# Real simulator frames for it, at low and high RMS and at magnitudes 8 and 10: the paper's optics
# with 20 modes calibrate in seconds, and the frames depend on the optics only.
GOLDEN_SIM := $(GOLDEN_ROOT)/sim
GOLDEN_SIM_FRAMES := $(GOLDEN_SIM)/m8_low/frames.npy $(GOLDEN_SIM)/m8_high/frames.npy $(GOLDEN_SIM)/m10_high/frames.npy
$(GOLDEN_SIM)/.stamp: $(SIM_BIN)
	$(SIM) calibrate --out $(GOLDEN_SIM)/calib --n-modes 20 --dm-act-across 10 --threads $(SIM_THREADS) 2>/dev/null
	$(SIM) dataset --calib $(GOLDEN_SIM)/calib --out $(GOLDEN_SIM)/m8_low --frames 1 --magnitude 8 --seed 21 --rms-min-nm 10 --rms-max-nm 40 2>/dev/null
	$(SIM) dataset --calib $(GOLDEN_SIM)/calib --out $(GOLDEN_SIM)/m8_high --frames 1 --magnitude 8 --seed 22 --rms-min-nm 150 --rms-max-nm 200 2>/dev/null
	$(SIM) dataset --calib $(GOLDEN_SIM)/calib --out $(GOLDEN_SIM)/m10_high --frames 1 --magnitude 10 --seed 23 --rms-min-nm 150 --rms-max-nm 200 2>/dev/null
	@touch $@
$(GOLDEN_ROOT)/default/build_hash.txt: $(GEN_STAMP) pwfs_codegen/golden.py pwfs_codegen/fma.py pwfs_codegen/golden_vectors.py $(GOLDEN_SIM)/.stamp
	$(PY) -m pwfs_codegen.golden_vectors --model $(GEN_MODEL) --calib $(GEN_CALIB) --out $(@D) --storage $(STORAGE) --conv-precision $(CONV_PRECISION) --prefix $(GEN_PREFIX) --saturation-adu $(SATURATION_ADU) $(GEN_GATE_ARG) --frames 1 --sim-frames $(GOLDEN_SIM_FRAMES)
$(BUILD)/tests/golden_default: $(BUILD)/bin/pwfs-golden $(GOLDEN_ROOT)/default/build_hash.txt
	@mkdir -p $(@D)
	printf '#!/bin/sh\n# generated by runtime_c/runtime.mk: the default (paper-size) model\nexec %s --dir %s "$$@"\n' $(abspath $(BUILD)/bin/pwfs-golden) $(abspath $(GOLDEN_ROOT)/default) > $@
	chmod +x $@
ifeq ($(findstring sanitize,$(EXTRA_CFLAGS)),)
EXTRA_C_TESTS += $(BUILD)/tests/golden_default
endif
.PHONY: golden
golden: $(EXTRA_C_TESTS)

# `make latency [LATENCY_CALLS=N] [LATENCY_ARGS=...]`: build/bin/pwfs-latency (the default model)
# on that set's golden frames, every path, SIMD kernel variant and thread count (runtime_c/README.md;
# LATENCY_ARGS="--kernels all" adds ref, about a second per call on a paper-size CNN).
LATENCY_CALLS ?= 10000
LATENCY_ARGS ?=
.PHONY: latency
latency: $(BUILD)/bin/pwfs-latency $(GOLDEN_ROOT)/default/build_hash.txt
	$< --frames $(GOLDEN_ROOT)/default/frames_u16.npy --calls $(LATENCY_CALLS) $(LATENCY_ARGS)

# The install: libpwfsrec.a and libpwfsrec_c99.a (the same model on the plain-C99 core, for an
# integrator whose own threads run pwfsrec_run_part), headers, a .pc for each, the CLI, and what
# proves the library on the target machine with no source or build tree: the golden vectors of its
# own model (the default set above, the one `make golden` checks) in
# share/pwfsrec/golden/<build hash>/ with a manifest (model, build hash, SHA-256 of each file and of
# the installed libpwfsrec.a), and a pwfs-golden linked from the archive just installed through the
# .pc just installed (so the link proves the .pc's Cflags and Libs too).
# `pwfs-golden --installed` finds the vectors from its own location (runtime_c/README.md).
# pwfs-latency is linked the same way: the integrator times the installed archive itself on the RTC
# machine (its golden frames as input), which a latency measured in the build tree does not show.
GOLDEN_DEFAULT := $(GOLDEN_ROOT)/default
INSTALL_PC_ENV = PKG_CONFIG_LIBDIR=$(DESTDIR)$(PREFIX)/lib/pkgconfig PKG_CONFIG_SYSROOT_DIR=$(DESTDIR)
.PHONY: install
install: $(RT_LIB) $(RT_C99_LIB) $(BUILD)/bin/pwfs-reconstruct $(GOLDEN_DEPS) $(LATENCY_DEPS) $(GOLDEN_DEFAULT)/build_hash.txt
	install -d $(DESTDIR)$(PREFIX)/lib/pkgconfig $(DESTDIR)$(PREFIX)/include $(DESTDIR)$(PREFIX)/bin
	install -m 644 $(RT_LIB) $(RT_C99_LIB) $(DESTDIR)$(PREFIX)/lib/
	install -m 644 $(RT_INC_DIR)/*.h $(DESTDIR)$(PREFIX)/include/
	install -m 755 $(BUILD)/bin/pwfs-reconstruct $(DESTDIR)$(PREFIX)/bin/
	for pc in pwfsrec pwfsrec-c99; do $(call RT_PC_SED,$(PREFIX)) runtime_c/$$pc.pc.in > $(DESTDIR)$(PREFIX)/lib/pkgconfig/$$pc.pc; done
	$(CC) $(RT_BASE_CFLAGS) -Iruntime_c/tools -DPWFS_MODEL=$(GEN_PREFIX)_model $(GOLDEN_SRC) \
	  $$($(INSTALL_PC_ENV) pkg-config --cflags --libs --static pwfsrec) $(CMOCKA_LIBS) -o $(DESTDIR)$(PREFIX)/bin/pwfs-golden
	$(CC) $(RT_BASE_CFLAGS) -Iruntime_c/tools -DPWFS_MODEL=$(GEN_PREFIX)_model $(LATENCY_SRC) \
	  $$($(INSTALL_PC_ENV) pkg-config --cflags --libs --static pwfsrec) -o $(DESTDIR)$(PREFIX)/bin/pwfs-latency
	set -e; h=$$(cat $(GOLDEN_DEFAULT)/build_hash.txt); d=$(DESTDIR)$(PREFIX)/share/pwfsrec/golden/$$h; \
	  files="build_hash.txt $$(cd $(GOLDEN_DEFAULT) && echo *.npy)"; install -d $$d; \
	  for x in $$files; do install -m 644 $(GOLDEN_DEFAULT)/$$x $$d/; done; \
	  { echo 'pwfsrec-golden-manifest 1'; \
	    echo '# checked by PREFIX/bin/pwfs-golden --installed against PREFIX/lib/libpwfsrec.a (runtime_c/README.md)'; \
	    echo "model $$($(PY) -c 'import json, sys; print(json.load(open(sys.argv[1]))["name"])' $(GEN_MODEL)/manifest.json)"; \
	    echo "build_hash $$h"; \
	    echo "library $$(sha256sum < $(DESTDIR)$(PREFIX)/lib/libpwfsrec.a | cut -c1-64) ../../../../lib/libpwfsrec.a"; \
	    for x in $$files; do echo "file $$(sha256sum < $$d/$$x | cut -c1-64) $$x"; done; } > $$d/manifest.txt

# ---- The install proved from its prefix alone (tests/install_check.sh; in tests.mk's TEST_PARTS) -
# `make install` into a temporary prefix, its vectors taken from a private copy of the default set
# (mtimes kept, so nothing is regenerated) that is then removed, so the installed pwfs-golden has
# nothing but the prefix to read. A copy rather than moving $(GOLDEN_DEFAULT) away: under make -j,
# golden_default and example read that while this runs.
INSTALL_TEST := $(BUILD)/install-test
.PHONY: test-install
# install_check.sh also links tests/c/runtime/c99_run_part.c (the integrator's own threads) against
# the installed libpwfsrec_c99.a through the installed pwfsrec-c99.pc, with CC and CFLAGS as here.
test-install: $(GOLDEN_DEFAULT)/build_hash.txt $(GOLDEN_SIM)/.stamp $(RT_LIB) $(RT_C99_LIB) $(BUILD)/bin/pwfs-reconstruct $(GOLDEN_DEPS) $(LATENCY_DEPS) tests/c/runtime/c99_run_part.c
	rm -rf $(INSTALL_TEST) && mkdir -p $(INSTALL_TEST)/golden
	cp -a $(GOLDEN_DEFAULT) $(GOLDEN_SIM) $(INSTALL_TEST)/golden/
	$(MAKE) --no-print-directory install PREFIX=$(abspath $(INSTALL_TEST))/prefix GOLDEN_ROOT=$(INSTALL_TEST)/golden > /dev/null
	rm -rf $(INSTALL_TEST)/golden
	CC="$(CC)" CFLAGS="$(RT_BASE_CFLAGS)" tests/install_check.sh $(abspath $(INSTALL_TEST))/prefix

# ---- The example, against the installed library -------------------------------------------------
.PHONY: example
example: $(BUILD)/example/rtc_loop
$(BUILD)/example/rtc_loop: examples/rtc_loop.c $(RT_LIB) $(RT_PC)
	$(MAKE) --no-print-directory install PREFIX=$(abspath $(BUILD)/example/prefix) > /dev/null
	$(CC) $(CSTD) $(WARN) -O2 $< $$(PKG_CONFIG_PATH=$(abspath $(BUILD)/example/prefix)/lib/pkgconfig pkg-config --cflags --libs --static pwfsrec) -o $@
	$@

# ---- Runtime sanitizer and valgrind tiers (make test-runtime-sanitize; part of make test) ---------
# ASan + UBSan already cover the golden sets through tests/tests.mk's test-sanitize tier (it rebuilds
# EXTRA_C_TESTS with the sanitizers). Here: the worker and barrier under TSan (clang): the golden
# harness, then pwfs-latency's hundreds of calls per context for many hand-offs to the worker, and
# the caller's own two threads on the plain-C99 core (c99-run-part); valgrind's memcheck on the
# small set and on hyb_bf16 (the bf16 convs; every kernel variant valgrind runs, 1 and 2 threads).
TSAN_BUILD := $(BUILD)/tsan
.PHONY: test-runtime-sanitize test-tsan test-valgrind
test-runtime-sanitize: test-tsan test-valgrind
test-tsan:
	$(MAKE) --no-print-directory BUILD=$(TSAN_BUILD) CC=clang EXTRA_CFLAGS="-fsanitize=thread -fno-omit-frame-pointer" $(TSAN_BUILD)/golden/small/pwfs-golden $(TSAN_BUILD)/golden/small/pwfs-latency $(TSAN_BUILD)/golden/small/vectors/build_hash.txt
	TSAN_OPTIONS="halt_on_error=1 second_deadlock_stack=1" $(TSAN_BUILD)/golden/small/pwfs-golden --dir $(TSAN_BUILD)/golden/small/vectors
	TSAN_OPTIONS="halt_on_error=1 second_deadlock_stack=1" $(TSAN_BUILD)/golden/small/pwfs-latency --frames $(TSAN_BUILD)/golden/small/vectors/frames_u16.npy --calls 300 --kernels all
	$(MAKE) --no-print-directory BUILD=$(TSAN_BUILD) CC=clang EXTRA_CFLAGS="-fsanitize=thread -fno-omit-frame-pointer" $(TSAN_BUILD)/tests/c99_core
	TSAN_OPTIONS="halt_on_error=1 second_deadlock_stack=1" $(TSAN_BUILD)/tests/c99_core
test-valgrind: $(GOLDEN_ROOT)/small/pwfs-golden $(GOLDEN_ROOT)/small/pwfs-latency $(GOLDEN_ROOT)/small/vectors/build_hash.txt \
              $(GOLDEN_ROOT)/hyb_bf16/pwfs-golden $(GOLDEN_ROOT)/hyb_bf16/vectors/build_hash.txt
	valgrind -q --error-exitcode=3 --leak-check=full --errors-for-leak-kinds=definite $(GOLDEN_ROOT)/small/pwfs-golden --dir $(GOLDEN_ROOT)/small/vectors
	valgrind -q --error-exitcode=3 --leak-check=full --errors-for-leak-kinds=definite $(GOLDEN_ROOT)/hyb_bf16/pwfs-golden --dir $(GOLDEN_ROOT)/hyb_bf16/vectors
	valgrind -q --error-exitcode=3 --leak-check=full --errors-for-leak-kinds=definite $(GOLDEN_ROOT)/small/pwfs-latency --frames $(GOLDEN_ROOT)/small/vectors/frames_u16.npy --calls 50 --warmup 5 --kernels all
test: test-runtime-sanitize example

# ---- -O0 build of the small and hyb_bf16 sets: optimisation changes no bit (every variant, own tree) --
# OPT=-O0 for the runtime, the model and the harness, RT_SIMD_OPT=-O0 for the intrinsics kernels.
O0_BUILD := $(BUILD)/o0
.PHONY: test-o0
test-o0:
	$(MAKE) --no-print-directory BUILD=$(O0_BUILD) OPT="-O0 -g" RT_SIMD_OPT=-O0 $(O0_BUILD)/tests/golden_small $(O0_BUILD)/tests/golden_hyb_bf16
	$(O0_BUILD)/tests/golden_small
	$(O0_BUILD)/tests/golden_hyb_bf16
test: test-o0

# ---- Fuzz target on the frame-input path (libFuzzer, clang), short run in make test --------------
FUZZ_BUILD := $(BUILD)/fuzz
FUZZ_SECONDS ?= 15
.PHONY: test-fuzz
test-fuzz:
	$(MAKE) --no-print-directory BUILD=$(FUZZ_BUILD) CC=clang EXTRA_CFLAGS="-fsanitize=fuzzer-no-link,address,undefined -fno-sanitize-recover=all" $(FUZZ_BUILD)/lib/libpwfsrec_core.a $(FUZZ_BUILD)/golden/small/obj/model.o $(FUZZ_BUILD)/golden/small/obj/weights.o
	clang $(CSTD) $(WARN) -O1 -g -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all -Iruntime_c/include -DPWFS_MODEL=g_small_model tests/c/golden/fuzz_frame.c $(FUZZ_BUILD)/golden/small/obj/model.o $(FUZZ_BUILD)/golden/small/obj/weights.o $(FUZZ_BUILD)/lib/libpwfsrec_core.a -lm -pthread -o $(FUZZ_BUILD)/fuzz_frame
	@mkdir -p $(FUZZ_BUILD)/corpus
	set -o pipefail; $(FUZZ_BUILD)/fuzz_frame -max_total_time=$(FUZZ_SECONDS) -max_len=16384 -print_final_stats=1 $(FUZZ_BUILD)/corpus 2>&1 | tail -4
test: test-fuzz
