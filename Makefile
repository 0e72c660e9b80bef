# PWFS neural reconstructor toolchain: simulator -> trainer -> code generator -> RTC runtime.
# Each part adds its rules from its own fragment (<part>/<part>.mk); this file holds what they share.
#   make            build the simulator and (once generated) the runtime library
#   make demo       the main job, end to end on the small default configuration
#   make test       what CI runs: every test that fits ~10 minutes on 2 cores (tests/README.md)
#   make test-long  the slow tests on top of it: the paper's full grid, DDP training, a long fuzz run
SHELL := /bin/bash
.DEFAULT_GOAL := all
BUILD ?= build
CC ?= gcc
OPT ?= -O2 -g
# Strict C99 everywhere; -ffast-math is never used (it would break the exact-arithmetic contract).
CSTD := -std=c99 -D_POSIX_C_SOURCE=200809L
WARN := -Wall -Wextra -Werror -pedantic
CFLAGS_BASE := $(CSTD) $(WARN) $(OPT) $(EXTRA_CFLAGS)
# Recursive (=): evaluated when a recipe runs, i.e. after `deps` has installed the packages.
OPENBLAS_CFLAGS = $(shell pkg-config --cflags openblas 2>/dev/null)
OPENBLAS_LIBS = $(shell pkg-config --libs openblas 2>/dev/null || echo -lopenblas)
FFTW_LIBS := -lfftw3f -lfftw3
LAPACK_LIBS := -llapacke
CMOCKA_LIBS := -lcmocka

# Python: a venv outside the clone, keyed by requirements.txt (tools/venv.sh).
VENV_STAMP := $(BUILD)/venv-path
PY = "$$(cat $(VENV_STAMP))/bin/python"

.PHONY: all deps venv test test-long test-c test-py demo clean

# The default configuration: the model and calibration that `make`, `make test` and `make generate`
# build the library from when no MODEL (CALIB) is given. The source tree fixes it, never what an
# earlier run left in $(BUILD): the released model once RELEASED_MODEL holds one (its calibration in
# $(RELEASED_MODEL)/calib when it ships one, else CALIB: `make calibrate`), otherwise codegen's seeded
# random paper-size CNN and calibration. Nothing changes while the directory is absent.
RELEASED_MODEL ?= models/hybrid_quadrant_shape
RELEASED := $(if $(wildcard $(RELEASED_MODEL)/manifest.json),$(RELEASED_MODEL))
DEFAULT_MODEL := $(if $(RELEASED),$(RELEASED),$(BUILD)/models/random_paper_cnn)
DEFAULT_CALIB = $(if $(RELEASED),$(if $(wildcard $(RELEASED)/calib/metadata.json),$(RELEASED)/calib,$(CALIB)),$(BUILD)/calib/random_paper)
# The released model's gate, which adds the closed-loop path hybrid_gated (docs/arithmetic.md section
# 6b): below LO nm of the slopes estimate's RSS its bits, above HI the hybrid's, one LO,HI per flux
# bin of the model's linear base (magnitude ~< 8.3, 8.3-9.1, 9.1-9.85, ~> 9.85), fitted on closed
# loops with seeds the study does not use (docs/results.md, closed loop) for models/hybrid_quadrant_flux,
# whose flux edges the released model shares to 0.5 %. A MODEL given on the command line gets no gate
# unless GATE_RSS_NM names one.
RELEASED_GATE_RSS_NM := 35,45:40,50:50,62:60,75
GATE_RSS_NM ?= $(if $(MODEL),,$(if $(RELEASED),$(RELEASED_GATE_RSS_NM)))
all: deps

# The main job. Parts append their steps (the trainer adds training, export and generation; the
# evaluation its report).
demo: demo-sim

include mk/deps.mk
include sim_ref/sim_ref.mk
include mk/data.mk
-include pwfs_codegen/codegen.mk
-include runtime_c/runtime.mk
-include pwfs_trainer/trainer.mk
-include pwfs_evaluation/evaluation.mk
include mk/reproduce.mk
include mk/ship.mk
-include pwfs_bench/bench.mk
-include pwfs_loop/loop.mk
-include pwfs_bound/bound.mk
include tests/tests.mk

# The calibration the library is generated with: CALIB when given; with an explicit MODEL, CALIB's
# default (`make calibrate`) once it exists, as a trained model needs; without MODEL, DEFAULT_CALIB.
GEN_CALIB = $(if $(filter command% environment%,$(origin CALIB)),$(CALIB),$(if $(MODEL),$(if $(wildcard $(CALIB)/metadata.json),$(CALIB),$(DEFAULT_CALIB)),$(DEFAULT_CALIB)))

venv: $(VENV_STAMP)
$(VENV_STAMP): requirements.txt tools/venv.sh
	@mkdir -p $(BUILD)
	@tools/venv.sh > $@.tmp && mv $@.tmp $@

clean: .EXTRA_PREREQS :=
clean:
	rm -rf $(BUILD)
