# agplace: the two commands of the README's Quick start, each setting itself up from nothing.
#   make demo   synthetic town -> previews and a summary (later: dataset, training, evaluation)
#   make test   the test suite (pytest, fast tests; `make test-all` adds the slow ones)
SHELL := /bin/bash
.DEFAULT_GOAL := help

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
# The environment is rebuilt when a dependency file changes: the stamp is keyed on their hash.
DEPS_HASH := $(shell cat pyproject.toml Makefile 2>/dev/null | sha1sum | cut -c1-12)
STAMP  := $(VENV)/.agplace-deps-$(DEPS_HASH)

DEMO_DIR    ?= data/synthtown-demo
DEMO_PRESET ?= demo
DEMO_SEED   ?= 0

.PHONY: help setup demo test test-all system-deps clean-venv

help:
	@echo "make demo      generate the synthetic town ($(DEMO_DIR)), previews and a summary"
	@echo "make test      run the test suite (fast tests)"
	@echo "make test-all  run every test, the slow ones too"
	@echo "make setup     only create $(VENV) and install what is missing"

# open3d loads libusb-1.0 at import time; it is a Debian package, not a wheel.
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "[setup] installing libusb-1.0-0 (needed by open3d)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	  else \
	    echo "open3d needs the system library libusb-1.0-0: install it (e.g. 'sudo apt-get install libusb-1.0-0') and rerun"; \
	    exit 1; \
	  fi; \
	fi

$(STAMP):
	@test -n "$(PYTHON)" || { echo "agplace needs Python 3.11 (python3.11 not found)"; exit 1; }
	@test -x $(PY) || { echo "[setup] creating $(VENV) with $(PYTHON)"; $(PYTHON) -m venv $(VENV); }
	@$(PY) -c 'import sys; assert sys.version_info[:2] == (3, 11), sys.version' \
	  || { echo "$(VENV) is not Python 3.11: remove it (make clean-venv) and rerun"; exit 1; }
	@echo "[setup] torch 2.14.1 + torchvision 0.29.1"
	$(PIP) install -q torch==2.14.1 torchvision==0.29.1
	@# torch-scatter has no wheels: compile it against the torch just installed. A wheel cached
	@# from another torch fails to load (_scatter_cpu.so), hence --no-cache-dir and the import test.
	@$(PY) -c 'import torch_scatter' 2>/dev/null || { \
	  echo "[setup] building torch-scatter against torch $$($(PY) -c 'import torch; print(torch.__version__)') (a few minutes)"; \
	  $(PIP) install -q --no-build-isolation --no-cache-dir --force-reinstall --no-deps torch-scatter==2.1.2; }
	@echo "[setup] agplace (editable) and its dependencies"
	$(PIP) install -q -e '.[test]'
	@$(PY) -c 'import torch, torch_scatter, open3d, torchvision' || { echo "[setup] import check failed"; exit 1; }
	@rm -f $(VENV)/.agplace-deps-*
	@touch $@
	@echo "[setup] done"

setup: system-deps $(STAMP)

demo: setup
	$(PY) -m datasets_tools synthtown --out $(DEMO_DIR) --preset $(DEMO_PRESET) --seed $(DEMO_SEED)

test: setup
	$(PY) -m pytest

test-all: setup
	$(PY) -m pytest -m ''

clean-venv:
	rm -rf $(VENV)
