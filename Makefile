# Two entry points that work on a fresh machine: `make demo` and `make test`.
# `make logger-venv`: the lean runtime-only install for the car's logger (.venv-logger, no torch, no dev tools).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TORCH_PIN := torch==2.13.0

LOGGER_VENV := .venv-logger
LOGGER_STAMP := $(LOGGER_VENV)/.installed

.PHONY: demo test test-all test-report venv logger-venv train-extra dataset lint clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev,train]'
	touch $(STAMP)

venv: $(STAMP)

# Runtime only: numpy, python-can, cantools, onnxruntime (pyproject's [project] dependencies), no extras.
# Editable, like .venv: the package finds dbc/ and models/ in this checkout (the deployment is the checkout).
$(LOGGER_STAMP): pyproject.toml
	test -x $(LOGGER_VENV)/bin/python || $(PY) -m venv $(LOGGER_VENV)
	$(LOGGER_VENV)/bin/python -m pip install -q --upgrade pip
	$(LOGGER_VENV)/bin/python -m pip install -q -e .
	touch $(LOGGER_STAMP)

logger-venv: $(LOGGER_STAMP)
	@du -sh $(LOGGER_VENV)

demo: $(STAMP)
	$(BIN)/fsae-wheelload demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The season report in headless Chromium (slow-marked, so `make test` skips it; CI runs it here).
test-report: $(STAMP)
	$(BIN)/python -m pytest -q -m slow tests/test_report.py

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m ''

dataset: $(STAMP)
	$(BIN)/python -m tools.sim dataset --preset default --out data/sim

lint: $(STAMP)
	$(BIN)/ruff check fsae_wheelload tools tests

clean:
	rm -rf $(VENV) $(LOGGER_VENV) build *.egg-info
