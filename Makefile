# Two commands for a newcomer: `make demo` and `make test`. Both build .venv first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test bench evaluate clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,bench,mavsdk,fast]'
	touch $@

# ns-3 (520 MB) and Dask for `fgwp-mav evaluate` and its tests; the demo does not need them
$(VENV)/.evaluate: $(VENV)/.installed
	$(BIN)/python -m pip install --quiet -e '.[evaluate]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/fgwp-mav demo

test: $(VENV)/.evaluate
	$(BIN)/ruff check fgwp_mav fleet sim tests  # the rules of [tool.ruff.lint] in pyproject.toml
	$(BIN)/ruff format --check fgwp_mav fleet sim tests
	$(BIN)/mypy  # the packages of [tool.mypy] in pyproject.toml
	$(BIN)/lint-imports  # the layers (.importlinter)
	$(BIN)/python -m pytest -q

bench: $(VENV)/.installed
	$(BIN)/fgwp-mav bench --out bench-out

evaluate: $(VENV)/.evaluate
	$(BIN)/fgwp-mav evaluate --out evaluate-out

clean:
	rm -rf $(VENV) bench-out demo-out evaluate-out .pytest_cache .hypothesis .mypy_cache .ruff_cache
