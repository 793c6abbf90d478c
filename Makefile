# Entry points: `make demo` (install, then run the main job), `make test` (install, then lint
# and the whole test suite: what CI runs) and `make test-fast` (the suite without the tests
# marked slow). All create .venv themselves.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test test-fast install lint

$(BIN)/space: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev,pylon,ros2]'
	touch $@

install: $(BIN)/space

demo: install
	$(BIN)/space demo

lint: install
	$(BIN)/ruff format --check .
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest

# The edit-test loop: everything but the end-to-end tests marked slow (a few minutes).
test-fast: install
	$(BIN)/python -m pytest -m "not slow"
