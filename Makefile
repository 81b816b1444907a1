# slscan: `make demo` and `make test` set everything up on a fresh Debian machine with Python 3.11
# (a virtual environment in .venv, the package and its dependencies, and, when run as root,
# Debian's libllvm19 for Mitsuba's fast LLVM variant), then run the demo / the test suite.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.slscan-installed
# libllvm19: Mitsuba's fast LLVM variant; Xorg's dummy driver, xrandr, xwd and openbox: the
# projector-window tests (a real X server with two monitors, started by the test itself);
# libgomp1: OpenMP threads for the compiled kernels (thread-safe, unlike Numba's fallback);
# gcc and libc6-dev: the kernels' ahead-of-time build links them into an extension module.
APT_PACKAGES := libllvm19 xserver-xorg-core xserver-xorg-video-dummy x11-xserver-utils \
	x11-apps x11-utils openbox libgomp1 gcc libc6-dev
BENCH_APT_PACKAGES := libusb-1.0-0

.PHONY: demo test bench lint format system-deps apt-install bytecode kernels clean

# The package's own modules, compiled to bytecode before each run: an editable install gets
# none from pip, and where PYTHONDONTWRITEBYTECODE is set (CI images) every slscan command
# would compile some 60 modules again (0.13 s of a 2 s decode command). Up-to-date files are
# skipped; a stale one is only recompiled in memory, as without this.
PACKAGE_SOURCES := __init__.py _lazy.py allocator.py compiled.py compiled_ahead.py errors.py \
	acquisition decode triangulate \
	registration simulate pipeline

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# Debian packages the tests and the demo need beyond pip; installed only when running as root.
system-deps:
	@$(MAKE) --no-print-directory apt-install PACKAGES="$(APT_PACKAGES)"

apt-install:
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	  missing=""; \
	  for p in $(PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	  if [ -n "$$missing" ]; then \
	    echo "installing Debian packages:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	  fi; \
	fi

bytecode: $(STAMP)
	@$(BIN)/python -m compileall -q -j 0 $(PACKAGE_SOURCES)

# The compiled kernels built ahead of time for the command line (slscan.compiled_ahead: a
# command then never starts Numba, 1.9 s of CPU); rebuilt when a kernel or the signature list
# changes. Where the build fails, slscan uses Numba's kernels as before.
KERNELS_AHEAD := _kernels_ahead.json
$(KERNELS_AHEAD): $(STAMP) kernel_signatures.json build_kernels.py compiled_ahead.py \
		$(wildcard decode/*_kernel.py triangulate/*_kernel.py)
	@$(BIN)/python -m slscan.build_kernels || echo "slscan: kernels not built ahead of time" \
	  "(a C compiler and Python's headers are needed); Numba compiles them instead"

kernels: $(KERNELS_AHEAD)

demo: system-deps $(STAMP) bytecode kernels
	$(BIN)/slscan demo --out demo-out

# Test files run in parallel, one process per core (each file's tests in one process, so
# their module fixtures are built once).
test: system-deps $(STAMP) bytecode kernels
	$(BIN)/python -m pytest -q -n auto --dist loadfile

bench: system-deps $(STAMP) bytecode kernels
	@$(MAKE) --no-print-directory apt-install PACKAGES="$(BENCH_APT_PACKAGES)"
	$(BIN)/python -m pip install --quiet -e '.[bench]'
	$(BIN)/python benchmarks/run.py

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) demo-out benchmarks/out .pytest_cache .ruff_cache *.egg-info _kernels_ahead*
