# One-command set-up: every target creates .venv and installs what it needs.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
DEMO_OUT ?= demo_output

.PHONY: demo demo-quick paper test bench lint docs clean

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# The fast extra (numba: the bench's compiled frame and shot noise) is what lets the demo's bench keep up;
# the aot extra (aotpy) lets the demo's telemetry be written as AOT files (ttlqg export-aot).
$(VENV)/.installed: pyproject.toml $(BIN)/activate
	$(BIN)/python -m pip install --quiet -e '.[fast,aot]'
	touch $@

$(VENV)/.installed-test: pyproject.toml $(BIN)/activate
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@ $(VENV)/.installed

demo: $(VENV)/.installed
	$(BIN)/ttlqg demo --out $(DEMO_OUT)

demo-quick: $(VENV)/.installed
	$(BIN)/ttlqg demo --quick --out $(DEMO_OUT)

paper: $(VENV)/.installed
	$(BIN)/python examples/paper_simulations.py --out paper_output

test: $(VENV)/.installed-test
	$(BIN)/ruff check src tests examples benchmarks
	$(BIN)/python -m pytest

$(VENV)/.installed-docs: pyproject.toml $(BIN)/activate
	$(BIN)/python -m pip install --quiet -e '.[docs]'
	touch $@ $(VENV)/.installed

# The documentation site in docs/_build/html; -W: a warning fails the build (as in CI).
docs: $(VENV)/.installed-docs
	$(BIN)/python -m sphinx -W --keep-going -b html docs docs/_build/html
	$(BIN)/python docs/check_site.py docs/_build/html

# The benchmarks compare against Dask and pyRTC too: their extras.
$(VENV)/.installed-bench: pyproject.toml $(BIN)/activate
	$(BIN)/python -m pip install --quiet -e '.[fast,sweep,pyrtc]'
	touch $@ $(VENV)/.installed

bench: $(VENV)/.installed-bench
	$(BIN)/python benchmarks/run_all.py

lint: $(VENV)/.installed-test
	$(BIN)/ruff check src tests examples benchmarks

clean:
	rm -rf $(VENV) $(DEMO_OUT) paper_output build src/*.egg-info .pytest_cache .ruff_cache docs/_build docs/_generated docs/auto_examples
