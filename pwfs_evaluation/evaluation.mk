# evaluation: an exported model against the linear reconstructors on test sets -> a report
# (pwfs_evaluation/README.md). Uses the trainer's MODEL_DIR and TRAIN_RUN (pwfs_trainer/trainer.mk, included
# before this file) and mk/data.mk's CALIB and DEMO; every path is a variable.
#   make evaluate               model + run + test sets -> $(REPORT)/ (report.md, metrics.json, PNGs)
#   make test-evaluation        the evaluation's tests only (~40 s)
# EVAL_TESTS: dataset directories, or directories searched for test_m{mag}_p{fvalue} datasets.
# EVAL_COMPARE: LABEL=RUN_DIR of other training runs, evaluated in PyTorch beside the main model
# (trained on another magnitude or f-value, or without sample weights: the robustness and ablation
# figures appear when they are there; make reproduce-paper fills it in).
# Needs the C library built from EVAL_MODEL (demo-train does it); EVAL_ARGS=--no-c skips it.
EVAL_MODEL ?= $(MODEL_DIR)
EVAL_RUN ?= $(TRAIN_RUN)
EVAL_TESTS ?= $(DEMO)
EVAL_COMPARE ?=
EVAL_ARGS ?=
REPORT ?= $(BUILD)/report

.PHONY: evaluate demo-evaluate test-evaluation

evaluate: | $(VENV_STAMP)
	$(PY) -m pwfs_evaluation --model $(EVAL_MODEL) --run $(EVAL_RUN) --calib $(CALIB) \
	  $(addprefix --test ,$(EVAL_TESTS)) $(addprefix --compare ,$(EVAL_COMPARE)) \
	  --cli $(BUILD)/bin/pwfs-reconstruct --cache $(BUILD)/eval-cache --out $(REPORT) $(EVAL_ARGS)

# The end of `make demo`: after the C library is built from the trained model and the test set
# is simulated, the report.
demo: demo-evaluate
demo-evaluate: demo-train demo-sim
	$(MAKE) --no-print-directory evaluate

test-evaluation: | $(VENV_STAMP)
	$(PY) -m pytest -q tests/python/test_evaluation*.py $(PYTEST_ARGS)
