# The two commands of the README's quick start. Each builds a local virtualenv
# from pyproject.toml on first use (and whenever pyproject.toml changes).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo demo-view test lint bench soak clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,plots]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/uwb-gateway demo

# The demo with the live view in the browser: prints its URL (loopback), Ctrl-C stops.
demo-view: $(STAMP)
	$(VENV)/bin/uwb-gateway demo --view

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m mypy
	$(PY) -m pytest

# Every benchmark but the 30-minute soak (run it on its own: make soak).
bench: $(STAMP)
	for b in bench/bench_*.py; do [ $$b = bench/bench_soak.py ] || $(PY) $$b || exit 1; done

soak: $(STAMP)
	$(PY) bench/bench_soak.py

clean:
	rm -rf $(VENV) build *.egg-info
