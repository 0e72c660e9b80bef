# sim_ref: the C99 reference PWFS simulator -> build/bin/pwfs-sim
SIM_SRC := $(wildcard sim_ref/src/*.c)
SIM_OBJ := $(patsubst sim_ref/src/%.c,$(BUILD)/obj/sim_ref/%.o,$(SIM_SRC))
SIM_LIB_OBJ := $(filter-out $(BUILD)/obj/sim_ref/main.o,$(SIM_OBJ))
SIM_LIB := $(BUILD)/lib/libpwfssim.a
SIM_BIN := $(BUILD)/bin/pwfs-sim
PWFS_CODE_VERSION := $(shell git describe --always --dirty 2>/dev/null || echo unknown)
# -O3: the pyramid loops over 432^2 complex samples vectorise only at -O3 with gcc 12.
SIM_CFLAGS = $(CFLAGS_BASE) -O3 $(OPENBLAS_CFLAGS) -Isim_ref/src -pthread
SIM_LIBS = $(FFTW_LIBS) $(LAPACK_LIBS) $(OPENBLAS_LIBS) -lm -pthread

all: $(SIM_BIN)

$(BUILD)/obj/sim_ref/%.o: sim_ref/src/%.c $(wildcard sim_ref/src/*.h) | $(DEPS_STAMP)
	@mkdir -p $(@D)
	$(CC) $(SIM_CFLAGS) $(EXTRA_DEFS) -c $< -o $@

# The code version is recorded in every metadata.json; rebuild that object when it changes.
$(BUILD)/obj/sim_ref/metadata.o: EXTRA_DEFS = -DPWFS_CODE_VERSION='"$(PWFS_CODE_VERSION)"'
$(BUILD)/obj/sim_ref/metadata.o: $(BUILD)/.code-version
$(BUILD)/.code-version: FORCE
	@mkdir -p $(@D); echo '$(PWFS_CODE_VERSION)' | cmp -s - $@ || echo '$(PWFS_CODE_VERSION)' > $@
.PHONY: FORCE
FORCE:

$(SIM_LIB): $(SIM_LIB_OBJ)
	@mkdir -p $(@D)
	rm -f $@ && ar rcs $@ $^

$(SIM_BIN): $(BUILD)/obj/sim_ref/main.o $(SIM_LIB)
	@mkdir -p $(@D)
	$(CC) $(EXTRA_CFLAGS) $^ -o $@ $(SIM_LIBS)
