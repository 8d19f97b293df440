# paintlight: relightable assets from multi-light captures of paintings.
# Every target that needs the environment depends on $(STAMP), which builds .venv from nothing.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# every command reads the paintlight home from PAINTLIGHT_HOME (exported to them), so
# `PAINTLIGHT_HOME=/x make ingest` and `make ingest PAINTLIGHT_HOME=/x` both write into /x
PAINTLIGHT_HOME ?= paintlight-data
export PAINTLIGHT_HOME
DEMO_OUT := demo-output
COLLECTION ?= $(DEMO_OUT)/collection
BENCH_OUT ?= bench-results
WORKERS ?= 2
# variables that `make help` shows with their values
HELP_VARS := PAINTLIGHT_HOME DEMO_OUT COLLECTION BENCH_OUT WORKERS

.PHONY: help install demo ingest run test test-fast bench evaluate lint clean browser

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-22s %s\n", $$1, $$2}' \
	  | sed $(foreach v,$(HELP_VARS),-e 's|\$$($(v))|$($(v))|g')

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,fast]'
	# compile the numba kernels now (cached on disk), not at the first `workflow run --model paper`
	$(BIN)/python -m paintlight.warm
	# and the package's bytecode: where PYTHONDONTWRITEBYTECODE is set (CI, many container images)
	# every process otherwise compiles paintlight, workflow and catalog from source as it imports them
	$(BIN)/python -m compileall -q paintlight workflow catalog
	touch $(STAMP)

install: $(STAMP)  ## create .venv from nothing and install paintlight with test extras

browser:  ## install Debian's headless chromium for the viewer tests (skipped tests say so if this fails)
	@command -v chromium >/dev/null 2>&1 || { \
	  (apt-get update -qq && apt-get install -y -qq chromium >/dev/null) \
	  || echo "note: chromium could not be installed; browser tests will skip with that reason"; }

demo: $(STAMP)  ## sample collection -> ingest -> run ($(WORKERS) workers) -> query -> relit PNG + chart in $(DEMO_OUT)/
	rm -rf $(DEMO_OUT)
	mkdir -p $(DEMO_OUT)
	$(BIN)/workflow synth $(DEMO_OUT)/collection --size 384 288
	$(BIN)/workflow ingest $(DEMO_OUT)/collection
	$(BIN)/workflow run --workers $(WORKERS)
	$(BIN)/catalog list
	$(BIN)/catalog query --where medium = oil
	# lights in each capture's own convention: the oil's arc rig gives positions in mm, the dome directions
	$(BIN)/catalog render oil --light 350,120,900 -o $(DEMO_OUT)/oil-relit.png
	$(BIN)/catalog render dome --light 0.5,0.3,0.81 -o $(DEMO_OUT)/dome-relit.png
	$(BIN)/workflow evaluate $(DEMO_OUT)/collection --quick -o $(DEMO_OUT)/evaluation
	cp $(DEMO_OUT)/evaluation/psnr_vs_bytes.png $(DEMO_OUT)/chart.png
	@echo "demo done: $(DEMO_OUT)/oil-relit.png, $(DEMO_OUT)/dome-relit.png, $(DEMO_OUT)/chart.png; 'catalog list --home $(PAINTLIGHT_HOME)' shows the assets"

ingest: $(STAMP)  ## validate and tile COLLECTION=path into $(PAINTLIGHT_HOME)/captures/
	$(BIN)/workflow ingest $(COLLECTION)

run: $(STAMP)  ## fit every ingested capture that changed (local Dask cluster, WORKERS=$(WORKERS))
	$(BIN)/workflow run --workers $(WORKERS)

test: $(STAMP) browser  ## the whole test suite (what CI runs)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)  ## the inner loop: every test not marked slow (make test still runs them all)
	$(BIN)/python -m pytest -q -m "not slow"

bench: $(STAMP)  ## kernel, pipeline, throughput, scale and chain (1-100 MP) benchmarks -> $(BENCH_OUT)/*.json and charts
	$(BIN)/python -m bench.run -o $(BENCH_OUT)

evaluate: $(STAMP)  ## held-out evaluation of every method on the synthetic set and the real captures -> docs/
	$(BIN)/python -m bench.evaluation_record

lint: $(STAMP)  ## ruff
	$(BIN)/ruff check paintlight workflow catalog tests bench

clean:  ## remove the environment and generated output (never $(PAINTLIGHT_HOME))
	rm -rf $(VENV) $(DEMO_OUT) $(BENCH_OUT) demo-collection demo-collection.truth .pytest_cache .ruff_cache build *.egg-info
