# trainer: datasets -> CNN training -> exported model (pwfs_trainer/README.md). Uses mk/data.mk's CALIB,
# DEMO and sim_dataset; every path is a variable.
#   make train-model [TRAIN_CONFIG=demo|paper|file.json] [TRAIN_ARGS="--bf16=true ..."]
#   make export-model           -> $(MODEL_DIR)/manifest.json (+ model.onnx)
#   make test-trainer           the trainer's tests only (~30 s)
#   make trainer-speed          one training step of both CNNs, fp32 / bf16 / channels-last
TRAIN_CONFIG ?= demo
TRAIN_MAGNITUDE ?= 8
TRAIN_FVALUE ?= 2.0
# The demo's sizes: 6,000 + 300 frames, ~5.5 minutes of simulation on 2 cores (3,000 were too few
# for the CNN to beat the linear reconstructor from ~100 nm on: pwfs_trainer/config.py's presets).
TRAIN_FRAMES ?= 6000
VAL_FRAMES ?= 300
TRAIN_DATA ?= $(DEMO)/train_m$(TRAIN_MAGNITUDE)_p$(TRAIN_FVALUE)
VAL_DATA ?= $(DEMO)/val_m$(TRAIN_MAGNITUDE)_p$(TRAIN_FVALUE)
TRAIN_RUN ?= $(BUILD)/runs/$(TRAIN_CONFIG)
MODEL_DIR ?= $(BUILD)/model/$(TRAIN_CONFIG)
TRAIN_ARGS ?=

# The code generator's default model is the top Makefile's DEFAULT_MODEL (the released model, else
# codegen's seeded random one), whatever this BUILD holds. Until a released model is in the tree, an
# explicit `make generate` without MODEL asks for the trained demo model, and builds it (calibrate,
# simulate, train, export: ~15-20 min on 2 cores) when it is absent; `make` and `make test` never
# start that chain.
TRAINER_DEFAULT_MODEL := $(BUILD)/model/demo
ifneq ($(filter generate,$(MAKECMDGOALS)),)
ifeq ($(MODEL)$(RELEASED),)
DEFAULT_MODEL := $(TRAINER_DEFAULT_MODEL)
DEFAULT_CALIB = $(CALIB)
$(TRAINER_DEFAULT_MODEL)/manifest.json:
	$(MAKE) --no-print-directory export-model TRAIN_CONFIG=demo MODEL_DIR=$(TRAINER_DEFAULT_MODEL)
endif
endif

.PHONY: trainer-data train-model export-model demo-train test-trainer trainer-speed

# pwfs-sim decides whether an existing dataset is current (mk/data.mk), so this always asks it.
# Seeds: 1 train, 2 validation (demo-sim's test set uses 3).
trainer-data: calibrate
	@mkdir -p $(dir $(TRAIN_DATA)) $(dir $(VAL_DATA))
	$(call sim_dataset,$(TRAIN_DATA),$(TRAIN_FRAMES),$(TRAIN_MAGNITUDE),$(TRAIN_FVALUE),1)
	$(call sim_dataset,$(VAL_DATA),$(VAL_FRAMES),$(TRAIN_MAGNITUDE),$(TRAIN_FVALUE),2)

# Resumes from $(TRAIN_RUN)/ckpt.pt, or says it is done; refuses, naming the cause, when the data or
# the config changed (then remove $(TRAIN_RUN)).
train-model: trainer-data | $(VENV_STAMP)
	$(PY) -m pwfs_trainer.train --config $(TRAIN_CONFIG) --train $(TRAIN_DATA) --val $(VAL_DATA) \
	  --calib $(CALIB) --out $(TRAIN_RUN) $(TRAIN_ARGS)

# Deterministic, and an unchanged export leaves the files untouched, so codegen does not regenerate.
export-model: train-model
	$(PY) -m pwfs_trainer.export --ckpt $(TRAIN_RUN)/best.pt --out $(MODEL_DIR)

# The trainer's part of `make demo`: train and export, then generate and build the C library from
# that model. (pwfs_evaluation/evaluation.mk's demo-evaluate then writes the report.)
demo: demo-train
demo-train: export-model
	$(MAKE) --no-print-directory generate all MODEL=$(MODEL_DIR) CALIB=$(CALIB)
	@echo "demo: model $(MODEL_DIR), run log $(TRAIN_RUN)/log.json"

test-trainer: | $(VENV_STAMP)
	$(PY) -m pytest -q tests/python/test_trainer*.py $(PYTEST_ARGS)

trainer-speed: | $(VENV_STAMP)
	$(PY) -m pwfs_trainer.speed
