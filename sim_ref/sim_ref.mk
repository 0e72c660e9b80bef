# sim_ref: the C99 reference PWFS simulator -> build/bin/pwfs-sim
SIM_SRC := $(wildcard sim_ref/src/*.c)
SIM_OBJ := $(patsubst sim_ref/src/%.c,$(BUILD)/obj/sim_ref/%.o,$(SIM_SRC))
SIM_LIB_OBJ := $(filter-out $(BUILD)/obj/sim_ref/main.o,$(SIM_OBJ))
SIM_LIB := $(BUILD)/lib/libpwfssim.a
SIM_BIN := $(BUILD)/bin/pwfs-sim
SIM_CFLAGS := $(CFLAGS_BASE) $(OPENBLAS_CFLAGS) -Isim_ref/src -pthread
SIM_LIBS := $(FFTW_LIBS) $(LAPACK_LIBS) $(OPENBLAS_LIBS) -lm -pthread

all: $(SIM_BIN)

$(BUILD)/obj/sim_ref/%.o: sim_ref/src/%.c $(wildcard sim_ref/src/*.h) | $(DEPS_STAMP)
	@mkdir -p $(@D)
	$(CC) $(SIM_CFLAGS) -MMD -c $< -o $@

$(SIM_LIB): $(SIM_LIB_OBJ)
	@mkdir -p $(@D)
	rm -f $@ && ar rcs $@ $^

$(SIM_BIN): $(BUILD)/obj/sim_ref/main.o $(SIM_LIB)
	@mkdir -p $(@D)
	$(CC) $^ -o $@ $(SIM_LIBS)
