# PWFS neural reconstructor toolchain: simulator -> trainer -> code generator -> RTC runtime.
# Each part adds its rules from its own fragment (<part>/<part>.mk); this file holds what they share.
#   make            build the simulator and (once generated) the runtime library
#   make demo       the main job, end to end on the small default configuration
#   make test       every test tier that runs in a few minutes on 2 cores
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

.PHONY: all deps venv test test-c test-py demo clean
all: deps

# The main job. Parts append their steps (the trainer adds training, export, generation, evaluation).
demo: demo-sim

include mk/deps.mk
include sim_ref/sim_ref.mk
include mk/data.mk
-include codegen/codegen.mk
-include runtime_c/runtime.mk
-include trainer/trainer.mk
include mk/reproduce.mk
-include bench/bench.mk
-include loop/loop.mk
include tests/tests.mk

venv: $(VENV_STAMP)
$(VENV_STAMP): requirements.txt tools/venv.sh
	@mkdir -p $(BUILD)
	@tools/venv.sh > $@.tmp && mv $@.tmp $@

clean:
	rm -rf $(BUILD)
