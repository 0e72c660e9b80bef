# trainer: datasets -> CNN training -> exported model (trainer/README.md). Nothing here is part of
# `all`: training is minutes to hours. Every path is a variable, so `make demo` (or a user) can point
# the rules at other data.
#   make train-model [TRAIN_CONFIG=demo|paper|file.json] [TRAIN_ARGS="--bf16=true ..."]
#   make export-model           -> $(MODEL_DIR)/manifest.json (+ model.onnx)
#   make test-trainer           the trainer's tests only (~30 s)
#   make trainer-speed          one training step of both CNNs, fp32 / bf16 / channels-last
# The code generator's default model is $(TRAINER_DEFAULT_MODEL)/manifest.json: depending on it
# builds the demo calibration, datasets, training run and export when they are absent.
TRAIN_CONFIG ?= demo
TRAINER_DATA ?= $(BUILD)/data
TRAIN_CALIB ?= $(TRAINER_DATA)/calib
TRAIN_DATA ?= $(TRAINER_DATA)/train-m8
VAL_DATA ?= $(TRAINER_DATA)/val-m8
# The demo's sizes: 3,000 + 300 frames simulate in ~3-5 minutes on 2 cores at the paper's grid.
TRAIN_FRAMES ?= 3000
VAL_FRAMES ?= 300
TRAIN_MAGNITUDE ?= 8
TRAIN_RUN ?= $(BUILD)/runs/$(TRAIN_CONFIG)
MODEL_DIR ?= $(BUILD)/model/$(TRAIN_CONFIG)
TRAIN_ARGS ?=
TRAINER_DEFAULT_MODEL := $(BUILD)/model/demo
TRAINER_PY := $(wildcard trainer/*.py)

.PHONY: train-model export-model test-trainer trainer-speed

# Order-only prerequisites: the simulator binary changes with every commit (its code version), and
# calibration + datasets + training must not be redone for that. Remove a directory to redo it.
$(TRAIN_CALIB)/metadata.json: | $(SIM_BIN)
	@mkdir -p $(dir $(TRAIN_CALIB))
	$(SIM_BIN) calibrate --out $(TRAIN_CALIB)

$(TRAIN_DATA)/metadata.json: | $(TRAIN_CALIB)/metadata.json
	@mkdir -p $(dir $(TRAIN_DATA))
	$(SIM_BIN) dataset --calib $(TRAIN_CALIB) --out $(TRAIN_DATA) --frames $(TRAIN_FRAMES) \
	  --magnitude $(TRAIN_MAGNITUDE) --seed 1

$(VAL_DATA)/metadata.json: | $(TRAIN_CALIB)/metadata.json
	@mkdir -p $(dir $(VAL_DATA))
	$(SIM_BIN) dataset --calib $(TRAIN_CALIB) --out $(VAL_DATA) --frames $(VAL_FRAMES) \
	  --magnitude $(TRAIN_MAGNITUDE) --seed 2

# Training resumes from $(TRAIN_RUN)/ckpt.pt when run again, so an interrupted make just continues
# (and refuses, naming the cause, when the data or config changed: then remove $(TRAIN_RUN)).
train-model $(TRAIN_RUN)/best.pt: | $(TRAIN_DATA)/metadata.json $(VAL_DATA)/metadata.json $(VENV_STAMP)
	$(PY) -m trainer.train --config $(TRAIN_CONFIG) --train $(TRAIN_DATA) --val $(VAL_DATA) \
	  --calib $(TRAIN_CALIB) --out $(TRAIN_RUN) $(TRAIN_ARGS)

$(MODEL_DIR)/manifest.json: $(TRAIN_RUN)/best.pt $(TRAINER_PY) | $(VENV_STAMP)
	$(PY) -m trainer.export --ckpt $(TRAIN_RUN)/best.pt --out $(MODEL_DIR)

export-model: $(MODEL_DIR)/manifest.json

test-trainer: | $(VENV_STAMP)
	$(PY) -m pytest -q tests/python/test_trainer*.py $(PYTEST_ARGS)

trainer-speed: | $(VENV_STAMP)
	$(PY) -m trainer.speed
