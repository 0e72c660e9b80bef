# bound: the reference accuracy bound, a non-linear ML / MAP estimator of the KL coefficients from
# one frame through a differentiable model of the optics (pwfs_bound/README.md). Reads a dataset (and the
# calibration it names); nothing reads its output.
#   make bound BOUND_DATA=DIR BOUND_FRAMES=N BOUND_OUT=FILE.npy [BOUND_MODES=400] [BOUND_ARGS="--map"]
BOUND_MODES ?= 400
BOUND_ARGS ?=

.PHONY: bound
bound: $(VENV_STAMP)
	@test -n "$(BOUND_DATA)" -a -n "$(BOUND_FRAMES)" -a -n "$(BOUND_OUT)" || \
	  { echo "make bound: give BOUND_DATA=DIR BOUND_FRAMES=N BOUND_OUT=FILE.npy" >&2; exit 2; }
	$(PY) -m pwfs_bound --data $(BOUND_DATA) --frames $(BOUND_FRAMES) --out $(BOUND_OUT) \
	  --modes $(BOUND_MODES) $(BOUND_ARGS)
