# The two commands of a fresh machine: each sets up .venv on first use (and again when
# pyproject.toml changes), then runs. The pip route without make: README, "Install".
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
# torch==2.13.0 is the CPU build this project's machines hold on local disk; any torch >= 2.4 works.
TORCH ?= torch==2.13.0

.PHONY: demo test

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet "$(TORCH)" -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/xvo demo --out out/demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest -n 2 -q
