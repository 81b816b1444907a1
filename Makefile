# slscan: `make demo` and `make test` set everything up on a fresh Debian machine with Python 3.11
# (a virtual environment in .venv, the package and its dependencies, and, when run as root,
# Debian's libllvm19 for Mitsuba's fast LLVM variant), then run the demo / the test suite.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.slscan-installed
# libllvm19: Mitsuba's fast LLVM variant; Xorg's dummy driver, xrandr, xwd and openbox: the
# projector-window tests (a real X server with two monitors, started by the test itself);
# libgomp1: OpenMP threads for the compiled kernels (thread-safe, unlike Numba's fallback).
APT_PACKAGES := libllvm19 xserver-xorg-core xserver-xorg-video-dummy x11-xserver-utils \
	x11-apps x11-utils openbox libgomp1
BENCH_APT_PACKAGES := libusb-1.0-0

.PHONY: demo test bench lint format system-deps apt-install bytecode clean

# The package's own modules, compiled to bytecode before each run: an editable install gets
# none from pip, and where PYTHONDONTWRITEBYTECODE is set (CI images) every slscan command
# would compile some 60 modules again (0.13 s of a 2 s decode command). Up-to-date files are
# skipped; a stale one is only recompiled in memory, as without this.
PACKAGE_SOURCES := __init__.py _lazy.py compiled.py errors.py acquisition decode triangulate \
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

demo: system-deps $(STAMP) bytecode
	$(BIN)/slscan demo --out demo-out

# Test files run in parallel, one process per core (each file's tests in one process, so
# their module fixtures are built once).
test: system-deps $(STAMP) bytecode
	$(BIN)/python -m pytest -q -n auto --dist loadfile

bench: system-deps $(STAMP) bytecode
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
	rm -rf $(VENV) demo-out benchmarks/out .pytest_cache .ruff_cache *.egg-info
