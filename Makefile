# ballplate: two commands do all the set-up on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# the browser tests drive Debian's Chromium (tests/dashboard); installed when missing
CHROMIUM := /usr/bin/chromium
# the Gymnasium window test (render_mode="human") runs on a virtual display
XVFB := /usr/bin/xvfb-run
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: demo test bench soak lint clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# the package's bytecode, compiled ahead (an editable install leaves it to the first
# import, which does not write it where PYTHONDONTWRITEBYTECODE is set: every start then
# compiles ~80 modules from source); up to date in ~0.1 s
PYC := $(BIN)/python -m compileall -q src > /dev/null

demo: $(STAMP)
	$(PYC)
	MPLBACKEND=Agg $(BIN)/ballplate demo

$(CHROMIUM):
	$(SUDO) apt-get update -qq
	DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq chromium

$(XVFB):
	$(SUDO) apt-get update -qq
	DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq xvfb

# the suite on every core (pytest-xdist; a test file's tests stay on one worker, which
# keeps its module fixtures); TEST_WORKERS=0 runs it in this process
TEST_WORKERS ?= auto

test: $(STAMP) $(CHROMIUM) $(XVFB)
	MPLBACKEND=Agg $(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile
	$(BIN)/ruff check src tests bench

# the benchmarks also need the MuJoCo anchor of the speed table (extra "bench")
$(VENV)/.bench: pyproject.toml $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	touch $(VENV)/.bench

bench: $(VENV)/.bench $(CHROMIUM)
	$(PYC)
	MPLBACKEND=Agg $(BIN)/python bench/run_all.py

# a simulated hour with a fault every minute (fast path) and 10 camera-in-the-loop
# minutes; `make bench` runs a short one (bench/soak.py --short)
soak: $(STAMP)
	MPLBACKEND=Agg $(BIN)/python bench/soak.py

lint: $(STAMP)
	$(BIN)/ruff check src tests bench

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info .pytest_cache
