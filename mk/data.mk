# Calibrations and datasets, made by the simulator. pwfs-sim itself decides whether an existing
# output is complete and current (same parameters and seed), so these rules always ask it.
SIM := $(BUILD)/bin/pwfs-sim
SIM_THREADS ?= 2
CALIB ?= $(BUILD)/calib/default

.PHONY: calibrate demo-sim
calibrate: $(SIM)
	$(SIM) calibrate --out $(CALIB) --threads $(SIM_THREADS)

# For rules that need a calibration to exist (the released model's library): made once (~3 min on 2
# cores); `make calibrate` is what refreshes it after the simulator changed.
$(CALIB)/metadata.json: | $(SIM)
	$(SIM) calibrate --out $(CALIB) --threads $(SIM_THREADS)

# $(call sim_dataset,OUT,FRAMES,MAGNITUDE,FVALUE,SEED): one dataset directory.
define sim_dataset
	$(SIM) dataset --calib $(CALIB) --out $(1) --frames $(2) --magnitude $(3) --fvalue $(4) \
	  --seed $(5) --threads $(SIM_THREADS)
endef

# The simulator part of the demo: the paper's optics, one magnitude-8 test set, and how the
# slopes linear reconstructor fares against wavefront RMS.
DEMO := $(BUILD)/demo
demo-sim: calibrate $(VENV_STAMP)
	$(call sim_dataset,$(DEMO)/test_m8_p2.0,1000,8,2.0,3)
	$(PY) tools/linear_summary.py $(DEMO)/test_m8_p2.0
