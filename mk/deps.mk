# System dependencies from Debian's packages. `make` installs what is missing when run as root,
# and otherwise stops with one line naming the packages to install.
# Every target waits for this step (.EXTRA_PREREQS, order-only: checking again rebuilds nothing), so
# no rule can run a compiler, valgrind or python before it; `make check-deps-order` proves it for
# each top-level target. Targets that must not need the packages clear it (`clean`, the check).
DEB_PACKAGES := gcc clang libclang-rt-dev make pkg-config valgrind libfftw3-dev libopenblas-dev \
  liblapacke-dev libcmocka-dev python3-venv
DEPS_STAMP := $(BUILD)/.deps-ok
.EXTRA_PREREQS := | $(DEPS_STAMP)

deps: $(DEPS_STAMP)
$(DEPS_STAMP): .EXTRA_PREREQS :=
$(DEPS_STAMP): mk/deps.mk
	@mkdir -p $(BUILD)
	@missing=""; \
	for h in fftw3.h cblas.h lapacke.h cmocka.h; do \
	  printf '#include <stddef.h>\n#include <stdarg.h>\n#include <setjmp.h>\n#include <stdint.h>\n#include <%s>\n' $$h | $(CC) $(OPENBLAS_CFLAGS) -E -x c - >/dev/null 2>&1 || missing="$$missing $$h"; \
	done; \
	for t in clang valgrind pkg-config; do command -v $$t >/dev/null || missing="$$missing $$t"; done; \
	command -v clang >/dev/null && { echo 'int main(void) { return 0; }' | \
	  clang -fsanitize=thread -x c - -o /dev/null 2>/dev/null || missing="$$missing clang-runtime"; }; \
	python3 -c 'import venv, ensurepip' 2>/dev/null || missing="$$missing python3-venv"; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "deps: installing Debian packages (missing:$$missing)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(DEB_PACKAGES) >/dev/null || exit 1; \
	  else \
	    echo "deps: missing$$missing; run: sudo apt-get install $(DEB_PACKAGES)" >&2; exit 1; \
	  fi; \
	fi
	@touch $@
