# Two commands for a newcomer: `make demo` and `make test`. Both build .venv first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/fgwp-mav demo

test: $(VENV)/.installed
	$(BIN)/ruff check --select F,E9 fgwp_mav fleet sim tests
	$(BIN)/python -m pytest -q

bench: $(VENV)/.installed
	$(BIN)/fgwp-mav bench --out bench-out

clean:
	rm -rf $(VENV) bench-out demo-out .pytest_cache .hypothesis
