# occ-rx: every target makes its own virtual environment first.
#   .venv           everything: the receiver, torch and the trainer (make venv)
#   .venv-receiver  the receiver and its test tools only, no torch: what a Pi installs (make test-receiver)
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
RVENV ?= .venv-receiver
RBIN := $(RVENV)/bin
RSTAMP := $(RVENV)/.installed

.PHONY: help venv venv-receiver demo test typecheck test-receiver test-trainer golden models bench report soak clean aarch64-check

help:
	@echo "make demo    simulate a capture and decode it end to end, printing the packets"
	@echo "make test    type-check receiver/, then the receiver's tests (in a venv without torch) and the trainer's"
	@echo "make golden  regenerate the golden replay corpus's expected output (tests/golden/), on purpose"
	@echo "make models  retrain and export every shipped model into models/"
	@echo "make bench   reduced evaluation grid and speed table (a few minutes)"
	@echo "make report  full evaluation grid into docs/report/"
	@echo "make soak    100,000 frames through the daemon, dark scene and data: RSS and log volume (docs/daemon.md)"
	@echo "make aarch64-check  install and test the receiver on emulated arm64 Debian (root; Bookworm ~40 min on 2 cores; docs/pi.md)"

$(STAMP): pyproject.toml setup.py
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip 'setuptools>=77'
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[train,test,tx-test]'
	touch $(STAMP)

venv: $(STAMP)

# No torch, no trainer extra: the receiver's dependencies, its test tools (occ-tx's PIO assembler among them) and matplotlib for occ-eval's plots.
$(RSTAMP): pyproject.toml setup.py
	$(PY) -m venv $(RVENV)
	$(RBIN)/pip install -q --upgrade pip 'setuptools>=77'
	$(RBIN)/pip install -q -e '.[test,plots,tx-test]'
	touch $(RSTAMP)

venv-receiver: $(RSTAMP)

demo: $(STAMP)
	$(BIN)/python -m receiver.tools.demo

# make stops at the first step that fails; pytest exits 5 when it collects no test, which fails too.
test: typecheck test-receiver test-trainer

typecheck: $(RSTAMP)
	$(RBIN)/mypy

test-receiver: $(RSTAMP)
	@$(RBIN)/python -c "import importlib.util as u, sys; sys.exit('$(RVENV) holds torch' if u.find_spec('torch') else 0)"
	$(RBIN)/python -m pytest -q tests/receiver

test-trainer: $(STAMP)
	$(BIN)/python -m pytest -q tests/trainer

golden: $(RSTAMP)
	$(RBIN)/python -m tests.golden.regen

FAST_CARDS := models/cae1d_444us.json $(filter-out models/cae1d_444us.json,$(wildcard models/cae1d_*.json)) \
	models/cae1d-lite_444us.json $(filter-out models/cae1d-lite_444us.json,$(wildcard models/cae1d-lite_*.json)) \
	$(wildcard models/cae1d-int8_*.json) $(wildcard models/cae1d-lite-int8_*.json)

models: $(STAMP)
	$(BIN)/python -m trainer.make_models
	$(BIN)/python -m trainer.reproduce $(FAST_CARDS)
	$(BIN)/python -m trainer.reproduce models/cae-general-low.json models/cae-general-mid.json models/cae-general-high.json

bench: $(STAMP)
	$(BIN)/occ-eval --grid reduced --out build/bench

report: $(STAMP)
	$(BIN)/occ-eval --grid full --out docs/report

soak: $(RSTAMP)
	nice -n 10 $(RBIN)/python benchmarks/soak.py --frames 100000

aarch64-check: $(STAMP)
	sh scripts/aarch64-check.sh $(SUITES)

clean:
	rm -rf build .pytest_cache
