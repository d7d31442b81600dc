# bera: two commands. Each creates .venv when missing and installs the project into it.
#   make demo   the end-to-end job on the default settings
#   make test   the whole test suite

PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.bera-installed

.PHONY: demo test clean-venv

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# The torch build pinned here lies on this machine's disk; install it first so nothing
	# later pulls another build.
	$(BIN)/python -m pip install -q torch==2.14.1 torchvision==0.29.1
	$(BIN)/python -m pip install -q -e ".[dev,hf,ray,serve,lerobot]"
	# lerobot pins torch<2.11: its processor module runs with ours, so it goes in without its pins
	# (what it needs to import is the lerobot extra above)
	$(BIN)/python -m pip install -q --no-deps lerobot==0.4.4
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/bera demo --out runs/demo

test: $(STAMP)
	$(BIN)/python -m pytest

clean-venv:
	rm -rf $(VENV)
