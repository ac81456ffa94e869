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

# MAVProxy, an independent peer in tests/test_forward.py. Without its dependencies: they pull
# vtk and OpenCV (850 MB) for map and camera modules that a headless relay never loads; the two
# it does import come separately
$(VENV)/.peers: $(VENV)/.installed
	$(BIN)/python -m pip install --quiet 'pynmeagps>=1.0' 'defusedxml>=0.7'
	$(BIN)/python -m pip install --quiet --no-deps 'MAVProxy>=1.8.70,<1.9'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/fgwp-mav demo

test: $(VENV)/.evaluate $(VENV)/.peers
	$(BIN)/ruff check fgwp_mav fleet sim tests  # the rules of [tool.ruff.lint] in pyproject.toml
	$(BIN)/ruff format --check fgwp_mav fleet sim tests
	$(BIN)/mypy  # the packages of [tool.mypy] in pyproject.toml
	$(BIN)/lint-imports  # the layers (.importlinter)
	# every core, a test file per worker (module fixtures run once); no skip for a missing MAVProxy
	FGWP_MAV_REQUIRE_PEERS=1 $(BIN)/python -m pytest -q -n auto --dist loadfile

bench: $(VENV)/.installed
	$(BIN)/fgwp-mav bench --out bench-out

evaluate: $(VENV)/.evaluate
	$(BIN)/fgwp-mav evaluate --out evaluate-out

clean:
	rm -rf $(VENV) bench-out demo-out evaluate-out .pytest_cache .hypothesis .mypy_cache .ruff_cache
