# Two commands do everything: `make cosim` (the main job) and `make test`.
# Each target bootstraps the virtual environment at .venv from pyproject.toml and is
# idempotent: nothing is reinstalled or rebuilt while its inputs are unchanged.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
SHENZHEN_DATA_DIR ?= ../shared/data/shenzhen
export SHENZHEN_DATA_DIR
NET    := build/shenzhen/shenzhen.net.xml.gz

.PHONY: cosim test net lint clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $@

$(NET): $(STAMP) $(wildcard sumo_net/*.py) $(wildcard $(SHENZHEN_DATA_DIR)/*.mat)
	$(PY) -m sumo_net build

net: $(NET)
	$(PY) -m sumo_net check

# The paper's comparison: proposed, shortest, noshare, noshare +20 % fleet (two processes).
cosim: $(NET)
	$(PY) -m cosim compare

# The paper's study (hours of CPU: see cosim/sweep.py): 10 seeds per policy and a noshare
# fleet sweep, resumable; then the table with CIs. SWEEP_ARGS="--scheduler tcp://HOST:8786".
.PHONY: paper
paper: $(NET)
	$(PY) -m cosim sweep --config studies/paper.toml $(SWEEP_ARGS); rc=$$?; \
	if [ -f analysis/__main__.py ]; then $(PY) -m analysis table runs/paper --format markdown; fi; \
	exit $$rc

test: $(STAMP)
	$(PY) -m pytest -q

# HTML report of the latest comparison under runs/ (runs/report/index.html, opens offline).
.PHONY: report
report: $(STAMP)
	$(PY) -m analysis report

lint: $(STAMP)
	$(PY) -m ruff check sumo_net cosim planner analysis tests

clean:
	rm -rf build runs .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -not -path './$(VENV)/*' -exec rm -rf {} +
