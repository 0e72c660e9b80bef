# codegen: exported model (+ calibration) -> C99 sources in build/generated/ (pwfs_codegen/README.md).
#   make generate [MODEL=dir] [CALIB=dir] [GEN_PREFIX=pwfsnet] [STORAGE=fp32|fp16|bf16] [CONV_PRECISION=fp32|bf16]
# Without MODEL: DEFAULT_MODEL, for now a seeded random paper-shaped CNN built into build/ (the
# trainer's fragment, included later, may set DEFAULT_MODEL to its default export plus a rule that
# makes $(DEFAULT_MODEL)/manifest.json). Without CALIB: DEFAULT_CALIB, for now a seeded random
# calibration (sim_ref may point it at its default calibration the same way).
GEN_DIR := $(BUILD)/generated
GEN_PREFIX ?= pwfsnet
# The library's default is the fast build: linear weights in bf16 (STORAGE) and every conv after
# the first in bf16 (CONV_PRECISION, docs/arithmetic.md section 4b): 1.6-1.8 x faster than fp32 on
# an AVX512_BF16 CPU, 1.2 x with AVX2 alone, and the released model's card moves by <= 0.007 nm
# (docs/results.md). STORAGE=fp32 CONV_PRECISION=fp32 is the fp32 reference build (the generator's
# own defaults, python -m pwfs_codegen generate).
STORAGE ?= bf16
SATURATION_ADU ?= 65535
CONV_PRECISION ?= bf16
CODEGEN_SRC := $(wildcard pwfs_codegen/*.py pwfs_codegen/templates/*.j2)
DEFAULT_MODEL ?= $(BUILD)/models/random_paper_cnn
DEFAULT_CALIB ?= $(BUILD)/calib/random_paper
# recursive (=) so a fragment included after this one can still change the defaults
GEN_MODEL = $(if $(MODEL),$(MODEL),$(DEFAULT_MODEL))
# CALIB given on the command line (or environment) is used as is; mk/data.mk's default
# ($(BUILD)/calib/default, made by `make calibrate`) is used once it exists, else DEFAULT_CALIB.
GEN_CALIB = $(if $(filter command% environment%,$(origin CALIB)),$(CALIB),$(if $(wildcard $(CALIB)/metadata.json),$(CALIB),$(DEFAULT_CALIB)))
# GATE_RSS_NM=LO,HI adds the hybrid_gated path (docs/arithmetic.md section 6b) to a model with a
# hybrid path: the slopes estimate below LO nm of its RSS, the hybrid above HI. Empty: none.
GATE_RSS_NM ?=
GEN_GATE_ARG = $(if $(strip $(GATE_RSS_NM)),--gate-rss-nm $(strip $(GATE_RSS_NM)))
GEN_ARGS = --model $(GEN_MODEL) --calib $(GEN_CALIB) --prefix $(GEN_PREFIX) --storage $(STORAGE) --saturation-adu $(SATURATION_ADU) --conv-precision $(CONV_PRECISION) $(GEN_GATE_ARG)
GEN_FILES := $(GEN_DIR)/$(GEN_PREFIX).h $(GEN_DIR)/$(GEN_PREFIX).c $(GEN_DIR)/$(GEN_PREFIX)_weights.S
GEN_STAMP := $(GEN_DIR)/.stamp

.PHONY: generate codegen-force
generate: $(GEN_STAMP)

# The argument line is a file rewritten only when it changes, so a new MODEL= regenerates.
$(GEN_DIR)/.args: codegen-force
	@mkdir -p $(@D)
	@echo '$(GEN_ARGS)' | cmp -s - $@ || echo '$(GEN_ARGS)' > $@

.SECONDEXPANSION:
$(GEN_STAMP): $(CODEGEN_SRC) $(GEN_DIR)/.args $$(GEN_MODEL)/manifest.json $$(GEN_CALIB)/metadata.json | $(VENV_STAMP)
	$(PY) -m pwfs_codegen generate $(GEN_ARGS) --out $(GEN_DIR)
	@touch $@
$(GEN_FILES): $(GEN_STAMP)

$(BUILD)/models/random_paper_cnn/manifest.json: pwfs_codegen/random_model.py pwfs_codegen/synthetic.py $(BUILD)/calib/random_paper/metadata.json | $(VENV_STAMP)
	$(PY) -m pwfs_codegen.random_model --out $(@D) --layout full --seed 1 --calib $(BUILD)/calib/random_paper --name random_paper_cnn
$(BUILD)/models/random_quadrant_cnn/manifest.json: pwfs_codegen/random_model.py pwfs_codegen/synthetic.py $(BUILD)/calib/random_paper/metadata.json | $(VENV_STAMP)
	$(PY) -m pwfs_codegen.random_model --out $(@D) --layout quadrants --seed 2 --calib $(BUILD)/calib/random_paper --name random_quadrant_cnn
$(BUILD)/calib/random_paper/metadata.json: pwfs_codegen/random_calib.py pwfs_codegen/synthetic.py | $(VENV_STAMP)
	$(PY) -m pwfs_codegen.random_calib --out $(@D) --seed 1
