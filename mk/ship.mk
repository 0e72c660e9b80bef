# The data behind the shipped reconstructor (models/, pwfs_trainer/README.md): noiseless frames of
# wavefronts at f-values 1.8, 2.0 and 2.2 (the trainer draws the detector noise anew each epoch),
# validation sets, and test sets whose seeds no training or model selection ever sees.
# Resumable: pwfs-sim skips every dataset that is complete, so rerun `make ship-data` after a stop.
SHIP ?= $(BUILD)/ship
SHIP_FVALUES ?= 2.0 1.8 2.2
# Training frames per f-value, simulated in chunks of SHIP_CHUNK frames (one dataset each, so an
# interrupted run loses at most one chunk and the set can grow later by adding chunks).
SHIP_CHUNKS ?= 2
SHIP_CHUNK ?= 5000
SHIP_VAL_FRAMES ?= 300
SHIP_TEST_FRAMES ?= 2000
SHIP_FTEST_FRAMES ?= 1000

.PHONY: ship-data
# Seeds: validation 401-403 (m9 413, m10 414 by re-drawing the f = 2.0 set's noise), test 501 (m9 509, m10 510 by re-drawing its noise), f-value tests
# 502-503, training 600 + 10 i + chunk. Every noiseless frame is kept (--save-noiseless).
ship-data: calibrate
	@mkdir -p $(SHIP)/data $(SHIP)/test
	@set -e; i=0; for p in $(SHIP_FVALUES); do i=$$((i + 1)); \
	  $(SIM) dataset --calib $(CALIB) --out $(SHIP)/data/val_m8_p$$p --frames $(SHIP_VAL_FRAMES) \
	    --magnitude 8 --fvalue $$p --seed $$((400 + i)) --save-noiseless --threads $(SIM_THREADS); \
	done
	$(SIM) noise --from $(SHIP)/data/val_m8_p2.0 --out $(SHIP)/data/val_m9_p2.0 --magnitude 9 --seed 413
	$(SIM) noise --from $(SHIP)/data/val_m8_p2.0 --out $(SHIP)/data/val_m10_p2.0 --magnitude 10 --seed 414
	$(SIM) dataset --calib $(CALIB) --out $(SHIP)/test/test_m8_p2.0 --frames $(SHIP_TEST_FRAMES) \
	  --magnitude 8 --fvalue 2.0 --seed 501 --save-noiseless --threads $(SIM_THREADS)
	$(SIM) noise --from $(SHIP)/test/test_m8_p2.0 --out $(SHIP)/test/test_m9_p2.0 --magnitude 9 --seed 509
	$(SIM) noise --from $(SHIP)/test/test_m8_p2.0 --out $(SHIP)/test/test_m10_p2.0 --magnitude 10 --seed 510
	@set -e; for c in $$(seq 0 $$(($(SHIP_CHUNKS) - 1))); do i=0; for p in $(SHIP_FVALUES); do i=$$((i + 1)); \
	  $(SIM) dataset --calib $(CALIB) --out $(SHIP)/data/train_m8_p$${p}_c$$c --frames $(SHIP_CHUNK) \
	    --magnitude 8 --fvalue $$p --seed $$((600 + 10 * i + c)) --save-noiseless --threads $(SIM_THREADS); \
	done; done
	@set -e; i=1; for p in 1.8 2.2; do i=$$((i + 1)); \
	  $(SIM) dataset --calib $(CALIB) --out $(SHIP)/test/test_m8_p$$p --frames $(SHIP_FTEST_FRAMES) \
	    --magnitude 8 --fvalue $$p --seed $$((500 + i)) --save-noiseless --threads $(SIM_THREADS); \
	done

# Training, export and evaluation of the shipped reconstructor (the `ship_shape` preset of
# pwfs_trainer/config.py: quadrant CNN on the residual of the flux-, shape- and RSS-scheduled slopes
# estimate, fresh detector noise every epoch at magnitudes 7.5-10.5, warm-started from the committed
# models/hybrid_quadrant_flux). Resumable like the data: rerun to continue. That parent model:
# `make reproduce SHIP_CONFIG=ship SHIP_NAME=hybrid_quadrant_flux SHIP=build/ship_flux` (warm-started
# from the committed magnitude-8 model models/hybrid_quadrant). That m8 model itself:
# `make reproduce SHIP_CONFIG=ship_m8 SHIP_NAME=hybrid_quadrant SHIP=build/ship_m8` (its own run
# directory; the data are the same, so link or copy build/ship/data and build/ship/test there). The
# fast variant models/hybrid_quadrant_flux_c8 (8 filters, pruned from the default, then trained):
# `make reproduce SHIP_CONFIG=ship_c8 SHIP_NAME=hybrid_quadrant_flux_c8 SHIP=build/ship_c8` (the same).
SHIP_NAME ?= hybrid_quadrant_shape
SHIP_CONFIG ?= ship_shape
SHIP_TRAIN_ARGS ?=
SHIP_TRAIN = $(foreach c,$(shell seq 0 $$(($(SHIP_CHUNKS) - 1))),$(foreach p,$(SHIP_FVALUES),$(SHIP)/data/train_m8_p$(p)_c$(c)))
SHIP_VAL = $(foreach p,$(SHIP_FVALUES),$(SHIP)/data/val_m8_p$(p)) $(SHIP)/data/val_m9_p2.0 $(SHIP)/data/val_m10_p2.0
SHIP_TESTS = $(foreach t,m8_p2.0 m9_p2.0 m10_p2.0 m8_p1.8 m8_p2.2,$(SHIP)/test/test_$(t))

.PHONY: reproduce ship-train ship-export ship-evaluate ship-release
# `make reproduce` remakes the released reconstructor from nothing: data, training, export, and its
# evaluation through the C library ($(SHIP)/report). `make ship-release` then copies it to models/.
reproduce: ship-evaluate
ship-train: ship-data | $(VENV_STAMP)
	$(PY) -m pwfs_trainer.train --config $(SHIP_CONFIG) --train $(SHIP_TRAIN) --val $(SHIP_VAL) --calib $(CALIB) \
	  --out $(SHIP)/run $(SHIP_TRAIN_ARGS)

ship-export: ship-train
	$(PY) -m pwfs_trainer.export --ckpt $(SHIP)/run/best.pt --out $(SHIP)/model --name $(SHIP_NAME) --calib $(CALIB)

# Through the C library built from the exported model (hybrid, slopes_gc and slopes paths).
ship-evaluate: ship-export
	$(MAKE) --no-print-directory generate all MODEL=$(SHIP)/model CALIB=$(CALIB)
	$(MAKE) --no-print-directory evaluate EVAL_MODEL=$(SHIP)/model EVAL_RUN=$(SHIP)/run \
	  EVAL_TESTS="$(SHIP_TESTS)" REPORT=$(SHIP)/report
	@echo "ship: report in $(SHIP)/report/report.md"

# Copies the exported model into the repository as the released one (no ONNX: the manifest and
# .npy files are the model; the card, models/$(SHIP_NAME)/README.md, is written from the report).
ship-release: ship-export
	@mkdir -p models/$(SHIP_NAME)
	cp $(SHIP)/model/manifest.json $(SHIP)/model/*.npy models/$(SHIP_NAME)/

# `make demo`'s part for the released reconstructor: after the demo has trained and evaluated its
# own small model (build/report/), the library is generated again from the released model (the
# default of `make generate`) and evaluated through it on the demo's test set, whose seed the released
# model never saw: $(REPORT)/released/. The closed-loop demo then runs on this library.
.PHONY: demo-released
demo: demo-released
demo-released: demo-evaluate
ifneq ($(RELEASED),)
	$(MAKE) --no-print-directory generate all CALIB=$(CALIB)
	$(PY) -m pwfs_evaluation --model $(RELEASED) --calib $(CALIB) --test $(DEMO)/test_m8_p2.0 --no-ridge \
	  --cli $(BUILD)/bin/pwfs-reconstruct --cache $(BUILD)/eval-cache --out $(REPORT)/released
	@echo "demo: the released model $(RELEASED) on the demo's test set: $(REPORT)/released/report.md"
else
	@echo "demo: no released model at $(RELEASED_MODEL); skipped its evaluation"
endif
