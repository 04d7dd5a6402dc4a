# Two commands for a fresh machine with only Python: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
VPR := $(VENV)/bin/vpr
DEMO ?= demo

.PHONY: setup demo test bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	touch $@

setup: $(VENV)/.installed

## Install, render a sample city, index it, query it and evaluate it.
demo: setup
	$(VPR) synth $(DEMO)/city --places 60 --seed 1
	$(VPR) index $(DEMO)/city --out $(DEMO)/index
	$(VPR) query $(DEMO)/index "$$(ls $(DEMO)/city/images/test/queries/*.jpg | head -n 1)" --top-k 5 --show $(DEMO)/query.png
	$(VPR) eval $(DEMO)/index $(DEMO)/city --out $(DEMO)/eval

## Install the test dependencies and run the whole suite.
test: setup
	$(PY) -m pytest -q tests

## Benchmarks (numbers, not pass/fail): indexing throughput, bytes per image, latency, ANN at 1M.
bench: setup
	$(PY) -m bench.run

clean:
	rm -rf $(DEMO) .pytest_cache
