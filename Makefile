# occ-rx: every target makes its own virtual environment first.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: help venv demo test models bench report clean aarch64-check

help:
	@echo "make demo    simulate a capture and decode it end to end, printing the packets"
	@echo "make test    run the test suite"
	@echo "make models  retrain and export every shipped model into models/"
	@echo "make bench   reduced evaluation grid and speed table (a few minutes)"
	@echo "make report  full evaluation grid into docs/report/"
	@echo "make aarch64-check  install and test the receiver on emulated arm64 Debian (root, slow; docs/pi.md)"

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[train,test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m receiver.tools.demo

test: $(STAMP)
	$(BIN)/python -m pytest -q tests

FAST_CARDS := models/cae1d_444us.json $(filter-out models/cae1d_444us.json,$(wildcard models/cae1d_*.json)) \
	models/cae1d-lite_444us.json $(filter-out models/cae1d-lite_444us.json,$(wildcard models/cae1d-lite_*.json)) \
	$(wildcard models/cae1d-int8_*.json) $(wildcard models/cae1d-lite-int8_*.json)

models: $(STAMP)
	$(BIN)/python -m trainer.make_models
	$(BIN)/python -m trainer.reproduce $(FAST_CARDS)

bench: $(STAMP)
	$(BIN)/python -m trainer.evaluate --grid reduced --out build/bench

report: $(STAMP)
	$(BIN)/python -m trainer.evaluate --grid full --out docs/report

aarch64-check: $(STAMP)
	sh scripts/aarch64-check.sh $(SUITES)

clean:
	rm -rf build .pytest_cache
