# flowswarm: the two commands a new user runs are `make demo` and `make test`.
# Each creates .venv with the project installed (editable, with test extras) when it is missing
# or older than pyproject.toml, so they work on a fresh machine with only Python 3.11 and make.

PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
OUT    ?= runs/demo

.PHONY: venv demo batch test test-fast lint bench report clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "flowswarm needs Python >= 3.11, found " + sys.version' 
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# The main job: the simulator plus one companion process per vehicle on the paper's 8-vehicle
# delta through Table 3's two obstacles (MAVLink + Zenoh on loopback), results table + figures.
demo: venv
	MPLBACKEND=Agg $(PY) -m flowswarm_lab.launcher up paper_delta_obstacles --out $(OUT)

# In-process batch runs of the paper's cases (point mass and quadcopter), no sockets.
batch: venv
	MPLBACKEND=Agg $(PY) -m flowswarm_lab.demo --out runs/batch

lint: venv
	$(VENV)/bin/ruff check .

# The tests that are not real-time flights run on two workers (a test file stays on one); the
# real-time flights of the whole system (marked "live") then run one at a time, so that each has
# the machine's spare CPU to itself.
FAST_TESTS := -m "not live" -n 2 --dist loadfile

test: venv lint
	MPLBACKEND=Agg $(PY) -m pytest -q $(FAST_TESTS)
	MPLBACKEND=Agg $(PY) -m pytest -q -m live

# Everything but the real-time flights of the whole system.
test-fast: venv lint
	MPLBACKEND=Agg $(PY) -m pytest -q $(FAST_TESTS)

bench: venv
	$(PY) -m flowswarm_lab.bench

# docs/results.md and its figures: the paper's cases, the three avoidance-law campaigns, the
# benchmarks (27 minutes on the 2-core AMD EPYC VM).
report: venv
	MPLBACKEND=Agg $(PY) -m flowswarm_lab.report --out docs

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
