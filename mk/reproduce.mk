# make reproduce-paper: the paper's own experiment at its scale, end to end and resumable: pwfs-sim skips
# every dataset that is complete, training resumes from its checkpoint, evaluation caches outputs.
# An interrupted `make reproduce-paper` is continued by running it again.
#   datasets: for each f-value, 17,100 train / 900 validation / 2,000 test frames at magnitude 8 with
#             their noiseless frames; magnitudes 9 and 10 re-draw only the detector noise (`noise`).
#   training: m8 p2.0 (the headline model), m9 p2.0, m8 p1.8, m8 p2.2 (f-value robustness), and m8 p2.0
#             without sample weights (the ablation); the paper's settings, with bf16 + channels-last on
#             a CPU (REPRO_TRAIN_ARGS).
#   then:     export, generate and build the C library from the headline model, and evaluate through it.
REPRO ?= $(BUILD)/reproduce
REPRO_TRAIN_FRAMES ?= 17100
REPRO_VAL_FRAMES ?= 900
REPRO_TEST_FRAMES ?= 2000
REPRO_FVALUES ?= 1.8 2.0 2.2
# REPRO_CONFIG=paper is the paper's optimiser (batch 256, lr 8e-5: for a GPU); REPRO_CONFIG=cpu is
# what 2 CPU cores can afford (quadrant layout, batch 64, lr 1e-3 cut on plateaus; pwfs_trainer/config.py),
# e.g. `make reproduce-paper REPRO_CONFIG=cpu REPRO_TRAIN_ARGS=--time_limit_min=35` (rerun to continue).
REPRO_CONFIG ?= paper
REPRO_TRAIN_ARGS ?= --bf16=true --channels_last=true
REPRO_RUN = $(REPRO)/runs/$(1)

.PHONY: reproduce-paper reproduce-data reproduce-train reproduce-evaluate
reproduce-paper: reproduce-evaluate

reproduce-data: calibrate
	@mkdir -p $(REPRO)/data $(REPRO)/test
	@set -e; i=0; for p in $(REPRO_FVALUES); do i=$$((i + 1)); \
	  $(SIM) dataset --calib $(CALIB) --out $(REPRO)/data/train_m8_p$$p --frames $(REPRO_TRAIN_FRAMES) \
	    --magnitude 8 --fvalue $$p --seed $$((100 + i)) --save-noiseless --threads $(SIM_THREADS); \
	  $(SIM) dataset --calib $(CALIB) --out $(REPRO)/data/val_m8_p$$p --frames $(REPRO_VAL_FRAMES) \
	    --magnitude 8 --fvalue $$p --seed $$((200 + i)) --save-noiseless --threads $(SIM_THREADS); \
	  $(SIM) dataset --calib $(CALIB) --out $(REPRO)/test/test_m8_p$$p --frames $(REPRO_TEST_FRAMES) \
	    --magnitude 8 --fvalue $$p --seed $$((300 + i)) --save-noiseless --threads $(SIM_THREADS); \
	done
	$(SIM) noise --from $(REPRO)/data/train_m8_p2.0 --out $(REPRO)/data/train_m9_p2.0 --magnitude 9 --seed 109
	$(SIM) noise --from $(REPRO)/data/val_m8_p2.0 --out $(REPRO)/data/val_m9_p2.0 --magnitude 9 --seed 209
	$(SIM) noise --from $(REPRO)/test/test_m8_p2.0 --out $(REPRO)/test/test_m9_p2.0 --magnitude 9 --seed 309
	$(SIM) noise --from $(REPRO)/test/test_m8_p2.0 --out $(REPRO)/test/test_m10_p2.0 --magnitude 10 --seed 310

# $(call repro_train,NAME,MAG,FVALUE,EXTRA_ARGS)
define repro_train
	$(PY) -m pwfs_trainer.train --config $(REPRO_CONFIG) --train $(REPRO)/data/train_m$(2)_p$(3) \
	  --val $(REPRO)/data/val_m$(2)_p$(3) --calib $(CALIB) --out $(call REPRO_RUN,$(1)) \
	  --no-progress $(REPRO_TRAIN_ARGS) $(4)
endef

reproduce-train: reproduce-data | $(VENV_STAMP)
	$(call repro_train,m8_p2.0,8,2.0,)
	$(call repro_train,m9_p2.0,9,2.0,)
	$(call repro_train,m8_p1.8,8,1.8,)
	$(call repro_train,m8_p2.2,8,2.2,)
	$(call repro_train,m8_p2.0_unweighted,8,2.0,--sample_weights=false)

reproduce-evaluate: reproduce-train
	$(PY) -m pwfs_trainer.export --ckpt $(call REPRO_RUN,m8_p2.0)/best.pt --out $(REPRO)/model/m8_p2.0
	$(MAKE) --no-print-directory generate all MODEL=$(REPRO)/model/m8_p2.0 CALIB=$(CALIB)
	$(MAKE) --no-print-directory evaluate EVAL_MODEL=$(REPRO)/model/m8_p2.0 \
	  EVAL_RUN=$(call REPRO_RUN,m8_p2.0) EVAL_TESTS=$(REPRO)/test REPORT=$(REPRO)/report \
	  EVAL_COMPARE="m9=$(call REPRO_RUN,m9_p2.0) p1.8=$(call REPRO_RUN,m8_p1.8) p2.2=$(call REPRO_RUN,m8_p2.2) unweighted=$(call REPRO_RUN,m8_p2.0_unweighted)"
	@echo "reproduce-paper: report in $(REPRO)/report/report.md"
