# agplace: the two commands of the README's Quick start, each setting itself up from nothing.
#   make demo   synthetic town -> aerial-ground dataset through a local tile server -> training -> evaluation
#   make test   the test suite (pytest, fast tests; `make test-all` adds the slow ones)
SHELL := /bin/bash
.DEFAULT_GOAL := help

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
# pip on some machines warns about configured local index folders that do not exist; drop that noise
# (pipefail keeps pip's own exit status)
QUIET_PIP := 2>&1 | { grep -v 'is ignored: it is neither a file nor a directory' || true; }
# The environment is rebuilt when a dependency file changes: the stamp is keyed on their hash. The releases
# are those of constraints.txt (the ones the README's numbers were measured with).
DEPS_HASH := $(shell cat pyproject.toml constraints.txt Makefile 2>/dev/null | sha1sum | cut -c1-12)
STAMP  := $(VENV)/.agplace-deps-$(DEPS_HASH)
# a fresh .venv with torch and the dependencies (measured 7.2 GB) plus pip's unpacking room
VENV_NEEDS_GIB ?= 8

# DEMO_PRESET=demo-full: the same town with KITTI-360-like sensors (the paper tables' town), in its own folders
DEMO_PRESET ?= demo
DEMO_DIR    ?= data/synthtown-$(DEMO_PRESET)
DEMO_AG     ?= data/synthtown-$(DEMO_PRESET)-ag
DEMO_RUN    ?= runs/synthtown-$(DEMO_PRESET)
DEMO_REPORT ?= reports/synthtown-$(DEMO_PRESET)
DEMO_SEED   ?= 0
# each stage's wall time is appended here and the list printed at the end of make demo
DEMO_TIMES  := $(DEMO_RUN).stage_times
# `$(call timed,NAME,COMMANDS)`: run COMMANDS in one shell and record how long they took as stage NAME
timed = t0=$$(date +%s); $(2); echo "$(1) $$(( $$(date +%s) - t0 ))" >> $(DEMO_TIMES)

.PHONY: help setup scatter demo test test-all system-deps clean-venv

help:
	@echo "make demo      synthetic town ($(DEMO_DIR)) -> aerial-ground dataset ($(DEMO_AG)) through a local tile server"
	@echo "               -> training ($(DEMO_RUN)) -> test-split evaluation ($(DEMO_REPORT))"
	@echo "make test      run the test suite (fast tests)"
	@echo "make test-all  run every test, the slow ones too"
	@echo "make setup     only create $(VENV) and install what is missing"
	@echo "make scatter   also build the optional torch-scatter (only the sparse benchmarks use it)"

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
	@# torch is a CUDA build: a fresh .venv takes 7.2 GB; a full disk half-way through breaks it in odd places
	@$(PY) -c 'import torch' 2>/dev/null || $(PY) -c 'import shutil, sys; \
	  free = shutil.disk_usage("$(VENV)").free / 2**30; need = $(VENV_NEEDS_GIB); \
	  sys.exit(0 if free >= need else f"[setup] only {free:.1f} GiB free for $(abspath $(VENV)), " \
	  f"which needs about {need} GiB (torch is a CUDA build): free some space and rerun")'
	@echo "[setup] torch 2.14.1 + torchvision 0.29.1"
	@set -o pipefail; $(PIP) install -q torch==2.14.1 torchvision==0.29.1 $(QUIET_PIP)
	@# the wheel test builds agplace without build isolation: the build backend comes from here
	@set -o pipefail; $(PIP) install -q -c constraints.txt 'setuptools>=68' wheel $(QUIET_PIP)
	@echo "[setup] agplace (editable) and its dependencies"
	@set -o pipefail; $(PIP) install -q -c constraints.txt -e '.[test,devkits]' $(QUIET_PIP)
	@# the nuScenes devkit's numpy < 2 pin is not a need (it runs on numpy 2): without its dependencies
	@set -o pipefail; $(PIP) install -q --no-deps -c constraints.txt nuscenes-devkit $(QUIET_PIP)
	@$(PY) -c 'import torch, open3d, torchvision, kitti360scripts, nuscenes' \
	  || { echo "[setup] import check failed"; exit 1; }
	@rm -f $(VENV)/.agplace-deps-*
	@touch $@
	@echo "[setup] done"

setup: system-deps $(STAMP)

# Opt-in: torch-scatter, which only benchmarks/sparse_scatter.py and sparse_conv.py compare against (agplace
# never imports it). It has no wheels: compiled against the torch installed above, a few minutes. A wheel
# cached from another torch fails to load (_scatter_cpu.so), hence --no-cache-dir and the import test.
scatter: setup
	@$(PY) -c 'import torch_scatter' 2>/dev/null || { \
	  echo "[scatter] building torch-scatter against torch $$($(PY) -c 'import torch; print(torch.__version__)') (a few minutes)"; \
	  set -o pipefail; $(PIP) install -q --no-build-isolation --no-cache-dir --force-reinstall --no-deps \
	    -c constraints.txt torch-scatter $(QUIET_PIP); }
	@$(PY) -c 'import torch_scatter' || { echo "[scatter] import check failed"; exit 1; }

# The demo's aerial tiles travel the real network path: synthtown's pyramid is served on 127.0.0.1 and
# fetched with the xyz source (cache, retries, rate limit), exactly as a public tile server would be.
demo: setup
	@mkdir -p $(dir $(DEMO_TIMES)); rm -f $(DEMO_TIMES)
	@set -e; $(call timed,town,$(PY) -m datasets_tools synthtown --out $(DEMO_DIR) --preset $(DEMO_PRESET) --seed $(DEMO_SEED))
	@set -e; t0=$$(date +%s); port_file=$$(mktemp); \
	$(PY) -m datasets_tools serve-tiles $(DEMO_DIR)/tiles --port 0 --port-file $$port_file >/dev/null & srv=$$!; \
	trap 'kill $$srv 2>/dev/null; rm -f $$port_file' EXIT; \
	for i in $$(seq 300); do [ -s $$port_file ] && break; sleep 0.1; done; \
	[ -s $$port_file ] || { echo "the local tile server did not start"; exit 1; }; \
	echo "[demo] building the aerial-ground dataset from http://127.0.0.1:$$(cat $$port_file)/ (xyz source)"; \
	$(PY) -m datasets_tools build --dataset synthtown --root $(DEMO_DIR) --out $(DEMO_AG) --source xyz \
	  --url "http://127.0.0.1:$$(cat $$port_file)/{maptype}/{z}/{x}/{y}.png" --user-agent "agplace-demo (local synthtown)" \
	  --attribution "synthetic tiles generated by agplace synthtown" --maptypes satellite,roadmap --zoom 20 --size 512 \
	  --rate 0 --concurrency 8 --grid 25; \
	echo "dataset $$(( $$(date +%s) - t0 ))" >> $(DEMO_TIMES)
	@set -e; $(call timed,verify,$(PY) -m datasets_tools verify $(DEMO_AG))
	@# training on the demo dataset; a finished run (marker file) newer than the town and than every shipped
	@# config (the recipe) is reused
	@t0=$$(date +%s); if [ -f $(DEMO_RUN)/done ] && [ $(DEMO_RUN)/done -nt $(DEMO_DIR)/synthtown.json ] && \
	  [ -z "$$(find agplace/configs -name '*.yaml' -newer $(DEMO_RUN)/done | head -n 1)" ]; then echo "[demo] training already done: $$(cat $(DEMO_RUN)/done)"; else \
	  echo "[demo] training AGPlace on $(DEMO_AG) with configs/synthtown.yaml (runs in $(DEMO_RUN))"; \
	  mkdir -p $(DEMO_RUN); \
	  $(PY) train.py fit --config configs/synthtown.yaml --data.root $(DEMO_AG) \
	    --trainer.default_root_dir $(DEMO_RUN) --trainer.logger.init_args.save_dir $(DEMO_RUN) \
	    --trainer.enable_progress_bar $$([ -t 2 ] && echo true || echo false) && \
	  ls -t $(DEMO_RUN)/logs/version_*/checkpoints/best-*.ckpt | head -n 1 > $(DEMO_RUN)/done; fi; \
	echo "training $$(( $$(date +%s) - t0 ))" >> $(DEMO_TIMES)
	@# the test split: satellite, road map and both; full sensors, camera failing, LiDAR failing; next to
	@# chance and the non-learned geometric baseline: in one forward pass (with the recall against the
	@# query-to-tile offset), with the 8 symmetries of the square (--tta dihedral), and on the 25 m grid
	@# database (the query's position unknown) with the geometric re-ranking and the position error (the
	@# floor on a grid: benchmarks/towns.py, minutes more than the demo's budget allows). The three
	@# tables go into $(DEMO_REPORT)/table.txt; a report newer than the training marker and this Makefile is reused.
	@t0=$$(date +%s); if [ $(DEMO_REPORT)/table.txt -nt $(DEMO_RUN)/done ] && [ $(DEMO_REPORT)/table.txt -nt Makefile ]; then \
	  echo "[demo] evaluation already done:"; cat $(DEMO_REPORT)/table.txt; echo; echo "report: $(DEMO_REPORT)"; else \
	  set -e; ckpt="$$(cat $(DEMO_RUN)/done)"; q=$$([ -t 2 ] || echo --quiet); \
	  echo "[demo] evaluating $$ckpt on the test split"; \
	  ev="$(PY) eval.py --config configs/synthtown.yaml --ckpt $$ckpt --data.root $(DEMO_AG) --split test $$q"; \
	  $$ev --maptype satellite roadmap both --drop none image lidar --thresholds 10 25 --baseline geometric \
	    --offset-curve 0 2.5 5 10 --out $(DEMO_REPORT)/single > /dev/null; \
	  $$ev --maptype satellite roadmap both --drop none image lidar --thresholds 10 25 --tta dihedral \
	    --out $(DEMO_REPORT)/tta > /dev/null; \
	  $$ev --database grid --maptype roadmap both --drop none image --rerank geometric --out $(DEMO_REPORT)/grid25 \
	    > /dev/null; \
	  for r in single tta grid25; do cat $(DEMO_REPORT)/$$r/table.txt; echo; done > $(DEMO_REPORT)/table.txt.tmp; \
	  mv $(DEMO_REPORT)/table.txt.tmp $(DEMO_REPORT)/table.txt; cat $(DEMO_REPORT)/table.txt; \
	  echo "reports: $(DEMO_REPORT)/{single,tta,grid25}"; fi; \
	echo "evaluation $$(( $$(date +%s) - t0 ))" >> $(DEMO_TIMES)
	@awk '{ t += $$2; printf "%s%s %d s", (NR > 1 ? ", " : "[demo] stage times: "), $$1, $$2 } END { printf " (make demo %d s, after set-up)\n", t }' $(DEMO_TIMES)

# the lint first (pyproject's [tool.ruff]: a few seconds), then the tests in TEST_WORKERS processes
# (pytest-xdist): most of the suite's time is single-threaded Python (imports, config parsing, data
# loading), so two processes on two cores finish it in about 6.5 min where one takes 8.3
TEST_WORKERS ?= 2
test: setup
	$(PY) -m ruff check
	$(PY) -m pytest -n $(TEST_WORKERS)

test-all: setup
	$(PY) -m ruff check
	$(PY) -m pytest -n $(TEST_WORKERS) -m ''

clean-venv:
	rm -rf $(VENV)
