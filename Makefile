# The two commands a user needs are `make demo` and `make test`; both bootstrap everything.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
export XDG_RUNTIME_DIR ?= /tmp/magicmap-xdg
export PYTHONUNBUFFERED := 1

.PHONY: demo test bench lint vulkan iproute2 chromium venv clean

$(STAMP): pyproject.toml constraints.txt
	@mkdir -p $(XDG_RUNTIME_DIR) && chmod 700 $(XDG_RUNTIME_DIR)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[test,bench]'
	@touch $(STAMP)

venv: $(STAMP)

vulkan:
	@bash deploy/ensure_vulkan.sh
	@mkdir -p $(XDG_RUNTIME_DIR) && chmod 700 $(XDG_RUNTIME_DIR)

iproute2:
	@bash deploy/ensure_iproute2.sh

chromium:
	@bash deploy/ensure_chromium.sh

demo: $(STAMP) vulkan
	$(VENV)/bin/magicmap demo

test: $(STAMP) vulkan iproute2 chromium
	$(VENV)/bin/ruff check .
	$(PY) -m pytest

bench: $(STAMP) vulkan iproute2 chromium
	$(PY) -m benchmarks.run_all

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
