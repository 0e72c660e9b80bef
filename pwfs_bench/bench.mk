# bench: `make bench` -> $(BENCH_OUT)/latency.json, latency.md, hist_*.png (pwfs_bench/README.md).
#   make bench [BENCH_CALLS=100000] [BENCH_CALLS_1T=...] [BENCH_MAX_S=0] [BENCH_FIFO=0] [BENCH_LOCK=1]
#              [BENCH_SHIPPED_CALLS=100000] [BENCH_SHIPPED_MAX_S=0]
#   make bench-smoke     a few hundred calls into $(BUILD)/bench-smoke (tests/python/test_bench.py)
# The kernels come from their own prefixed generations in $(BENCH_GEN) (fp32, fp16, bf16 storage):
# bp_<storage> = the paper-size model + the calibration (CNN, slopes and full-frame paths),
# bq_<storage> = the random quadrant model (CNN only), bs_lib = the shipped (default) model on its
# calibration as the library builds it (STORAGE, CONV_PRECISION: bf16 convs and weights by default),
# bs_fp32 = the same in fp32 (the reference variant); bp_bf16c = the paper build again with
# `--conv-precision bf16 --storage bf16` (every conv after the first in bf16, docs/arithmetic.md
# section 4b), all linked into one driver.
BENCH_OUT ?= $(BUILD)/bench
BENCH_GEN := $(BUILD)/bench/gen
BENCH_OBJ := $(BUILD)/bench/obj
BENCH_BIN := $(BUILD)/bench/bin/pwfs-bench
BENCH_OPENBLAS_BIN := $(BUILD)/bench/bin/pwfs-bench-openblas
BENCH_CALLS ?= 100000
BENCH_CALLS_1T ?= $(BENCH_CALLS)
BENCH_WARMUP ?= 1000
BENCH_MAX_S ?= 0
BENCH_MIN_CALLS ?= 2000
BENCH_PEER_CALLS ?= 20000
BENCH_SLOW_CALLS ?= 1000
BENCH_LOCK ?= 1
BENCH_FIFO ?= 0
BENCH_STORAGES := fp32 fp16 bf16
# The trained default model (`make demo`'s export) stands in for the CNN of its own layout (the demo
# configuration trains the quadrant CNN); the other layout is codegen's seeded random model. The
# calibration of `make calibrate` once it exists, else codegen's random one.
BENCH_DEMO_MODEL := $(BUILD)/model/demo
BENCH_DEMO_LAYOUT := $(if $(wildcard $(BENCH_DEMO_MODEL)/manifest.json),$(shell grep -q '"layout": *"quadrants"' $(BENCH_DEMO_MODEL)/manifest.json && echo quadrants || echo full))
BENCH_PAPER_MODEL ?= $(if $(filter full,$(BENCH_DEMO_LAYOUT)),$(BENCH_DEMO_MODEL),$(BUILD)/models/random_paper_cnn)
BENCH_QUAD_MODEL ?= $(if $(filter quadrants,$(BENCH_DEMO_LAYOUT)),$(BENCH_DEMO_MODEL),$(BUILD)/models/random_quadrant_cnn)
BENCH_CALIB := $(if $(wildcard $(BUILD)/calib/default/metadata.json),$(BUILD)/calib/default,$(BUILD)/calib/random_paper)
BENCH_FRAMES_FROM ?= $(BUILD)/demo/test_m8_p2.0/frames.npy
# The shipped reconstructor (`kernels["shipped"]`): the default model (DEFAULT_MODEL: the released one
# once $(RELEASED_MODEL) holds it, else codegen's seeded random paper CNN) on its calibration
# (DEFAULT_CALIB) in the library's storage and conv precision, built as bs_lib; its hybrid path when it
# has one, else cnn. `kernels["shipped_fp32"]`: the same model built in fp32 (bs_fp32).
BENCH_SHIPPED_MODEL ?= $(DEFAULT_MODEL)
BENCH_SHIPPED_CALIB ?= $(DEFAULT_CALIB)
BENCH_SHIPPED_STORAGE ?= $(STORAGE)
BENCH_SHIPPED_CONV ?= $(CONV_PRECISION)
BENCH_SHIPPED_CALLS ?= 100000
BENCH_SHIPPED_MAX_S ?= 0
# The smoke run (`make test`, through tests/python/test_bench.py) always measures codegen's seeded
# random models on the random calibration and synthetic frames (no dataset: `none`), in its own tree,
# whatever this BUILD holds.
ifneq ($(filter bench-smoke,$(MAKECMDGOALS)),)
BENCH_GEN := $(BUILD)/bench-smoke-build/gen
BENCH_OBJ := $(BUILD)/bench-smoke-build/obj
BENCH_BIN := $(BUILD)/bench-smoke-build/bin/pwfs-bench
BENCH_OPENBLAS_BIN := $(BUILD)/bench-smoke-build/bin/pwfs-bench-openblas
BENCH_PAPER_MODEL := $(BUILD)/models/random_paper_cnn
BENCH_QUAD_MODEL := $(BUILD)/models/random_quadrant_cnn
BENCH_CALIB := $(BUILD)/calib/random_paper
BENCH_FRAMES_FROM := none
BENCH_SHIPPED_MODEL := $(BUILD)/models/random_hybrid_quadrant
BENCH_SHIPPED_CALIB := $(BUILD)/calib/random_paper
BENCH_SHIPPED_STORAGE := bf16
BENCH_SHIPPED_CONV := bf16
endif
BENCH_SRC := pwfs_bench/pwfs_bench.c pwfs_bench/bench_util.c pwfs_bench/bench_util.h pwfs_bench/bench_floor.h

.PHONY: bench bench-smoke bench-build bench-force
bench-force:

# $(1) build name, $(2) storage, $(3) prefix, $(4) model dir, $(5) calibration dir or empty,
# $(6) conv precision or empty (fp32: the option left out, so the fp32 builds' .args, and so their
# generations, stay as they were)
define BENCH_MODEL_BUILD
$(BENCH_GEN)/$(1)/.args: bench-force
	@mkdir -p $$(@D)
	@echo '--model $(4) $(if $(5),--calib $(5)) --prefix $(3) --storage $(2)$(if $(6), --conv-precision $(6))' | cmp -s - $$@ || \
	  echo '--model $(4) $(if $(5),--calib $(5)) --prefix $(3) --storage $(2)$(if $(6), --conv-precision $(6))' > $$@
$(BENCH_GEN)/$(1)/.stamp: $(CODEGEN_SRC) $(BENCH_GEN)/$(1)/.args $(4)/manifest.json $(if $(5),$(5)/metadata.json) | $(VENV_STAMP)
	$$(PY) -m pwfs_codegen generate $$$$(cat $(BENCH_GEN)/$(1)/.args) --out $$(@D) > /dev/null
	@touch $$@
$(BENCH_OBJ)/$(3).o: $(BENCH_GEN)/$(1)/.stamp $(RT_HEADERS)
	@mkdir -p $$(@D)
	$(CC) $(RT_MODEL_CFLAGS) -I$(BENCH_GEN)/$(1) -c $(BENCH_GEN)/$(1)/$(3).c -o $$@
$(BENCH_OBJ)/$(3)_weights.o: $(BENCH_GEN)/$(1)/.stamp
	@mkdir -p $$(@D)
	$(CC) -c -Wa,-I$(BENCH_GEN)/$(1) $(BENCH_GEN)/$(1)/$(3)_weights.S -o $$@
BENCH_MODEL_OBJ += $(BENCH_OBJ)/$(3).o $(BENCH_OBJ)/$(3)_weights.o
BENCH_IDS += $(3)
endef
$(foreach s,$(BENCH_STORAGES),$(eval $(call BENCH_MODEL_BUILD,paper_$(s),$(s),bp_$(s),$(BENCH_PAPER_MODEL),$(BENCH_CALIB))))
$(foreach s,$(BENCH_STORAGES),$(eval $(call BENCH_MODEL_BUILD,quad_$(s),$(s),bq_$(s),$(BENCH_QUAD_MODEL),)))
$(eval $(call BENCH_MODEL_BUILD,shipped,$(BENCH_SHIPPED_STORAGE),bs_lib,$(BENCH_SHIPPED_MODEL),$(BENCH_SHIPPED_CALIB),$(filter bf16,$(BENCH_SHIPPED_CONV))))
$(eval $(call BENCH_MODEL_BUILD,shipped_fp32,fp32,bs_fp32,$(BENCH_SHIPPED_MODEL),$(BENCH_SHIPPED_CALIB)))
# The paper model's bf16-conv build (kernels["cnn_paper_bf16c_*"]): the same model and calibration;
# in the smoke tree the same random model, so it has the same id.
$(eval $(call BENCH_MODEL_BUILD,paper_bf16c,bf16,bp_bf16c,$(BENCH_PAPER_MODEL),$(BENCH_CALIB),bf16))

# The smoke run's stand-in for a released hybrid model: a seeded random quadrant CNN with a 4-table
# gain-scheduled linear base and a residual output (pwfs_codegen/random_model.py).
$(BUILD)/models/random_hybrid_quadrant/manifest.json: pwfs_codegen/random_model.py pwfs_codegen/synthetic.py $(BUILD)/calib/random_paper/metadata.json | $(VENV_STAMP)
	$(PY) -m pwfs_codegen.random_model --out $(@D) --layout quadrants --seed 3 --calib $(BUILD)/calib/random_paper \
	  --linear-base 4 --residual --name random_hybrid_quadrant

# The floors' loops, one object per instruction set (bench_floor.c picks one at run time).
BENCH_FLOOR_OBJ := $(BENCH_OBJ)/bench_floor.o $(BENCH_OBJ)/bench_floor_avx512.o $(BENCH_OBJ)/bench_floor_avx2.o \
                   $(BENCH_OBJ)/bench_floor_avx512bf16.o
$(BENCH_OBJ)/bench_floor.o: pwfs_bench/bench_floor.c pwfs_bench/bench_floor.h pwfs_bench/bench_floor_isa.h pwfs_bench/bench_util.h $(RT_HEADERS)
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) -c $< -o $@
$(BENCH_OBJ)/bench_floor_avx512.o: pwfs_bench/bench_floor_avx512.c pwfs_bench/bench_floor_isa.h
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) $(RT_AVX512_FLAGS) -c $< -o $@
$(BENCH_OBJ)/bench_floor_avx512bf16.o: pwfs_bench/bench_floor_avx512bf16.c pwfs_bench/bench_floor_isa.h
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) $(RT_AVX512BF16_FLAGS) -c $< -o $@
$(BENCH_OBJ)/bench_floor_avx2.o: pwfs_bench/bench_floor_avx2.c pwfs_bench/bench_floor_isa.h
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) $(RT_AVX2_FLAGS) -c $< -o $@
$(BENCH_BIN): $(BENCH_SRC) $(BENCH_FLOOR_OBJ) $(BENCH_MODEL_OBJ) $(RT_TOOL_SRC) $(RT_CORE_LIB)
	@mkdir -p $(@D)
	$(CC) $(RT_CFLAGS) -Iruntime_c/tools -DBENCH_MODELS='$(foreach p,$(BENCH_IDS),X($(p)))' pwfs_bench/pwfs_bench.c \
	  pwfs_bench/bench_util.c $(RT_TOOL_SRC) $(BENCH_FLOOR_OBJ) $(BENCH_MODEL_OBJ) -o $@ $(RT_CORE_LIB) $(RT_LIBS)
$(BENCH_OPENBLAS_BIN): pwfs_bench/bench_openblas.c pwfs_bench/bench_util.c pwfs_bench/bench_util.h $(RT_TOOL_SRC)
	@mkdir -p $(@D)
	$(CC) $(CFLAGS_BASE) -pthread $(OPENBLAS_CFLAGS) -Iruntime_c/tools pwfs_bench/bench_openblas.c pwfs_bench/bench_util.c \
	  $(RT_TOOL_SRC) -o $@ $(OPENBLAS_LIBS) -lm -pthread

bench-build: $(BENCH_BIN) $(BENCH_OPENBLAS_BIN)

BENCH_ARGS = --bin $(BENCH_BIN) --openblas-bin $(BENCH_OPENBLAS_BIN) --paper-model $(BENCH_PAPER_MODEL) \
  --quad-model $(BENCH_QUAD_MODEL) --calib $(BENCH_CALIB) --frames-from $(BENCH_FRAMES_FROM) \
  --lock $(BENCH_LOCK) --fifo $(BENCH_FIFO) --shipped-model $(BENCH_SHIPPED_MODEL) \
  --shipped-calib $(BENCH_SHIPPED_CALIB) --shipped-id bs_lib --shipped-fp32-id bs_fp32 \
  --paper-bf16c-id bp_bf16c
bench: bench-build | $(VENV_STAMP)
	$(PY) pwfs_bench/bench.py --out $(BENCH_OUT) $(BENCH_ARGS) --calls $(BENCH_CALLS) --calls-1t $(BENCH_CALLS_1T) \
	  --warmup $(BENCH_WARMUP) --max-seconds $(BENCH_MAX_S) --min-calls $(BENCH_MIN_CALLS) \
	  --peer-calls $(BENCH_PEER_CALLS) --slow-calls $(BENCH_SLOW_CALLS) --shipped-calls $(BENCH_SHIPPED_CALLS) \
	  --shipped-max-seconds $(BENCH_SHIPPED_MAX_S)
	@echo "bench: $(BENCH_OUT)/latency.md"

# For make test (through tests/python/test_bench.py): the same run, a few hundred calls, no timing checked.
BENCH_SMOKE_OUT ?= $(BUILD)/bench-smoke
bench-smoke: bench-build | $(VENV_STAMP)
	$(PY) pwfs_bench/bench.py --out $(BENCH_SMOKE_OUT) $(BENCH_ARGS) --smoke --calls 300 --calls-1t 200 --warmup 30 \
	  --min-calls 100 --peer-calls 200 --slow-calls 10 --shipped-calls 300 --shipped-max-seconds 0
