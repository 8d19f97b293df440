# paintlight: relightable assets from multi-light captures of paintings.
# Every target that needs the environment depends on $(STAMP), which builds .venv from nothing.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
HOME_DIR ?= paintlight-data
COLLECTION ?= demo-collection
DEMO_OUT := demo-output
BENCH_OUT ?= bench-results
WORKERS ?= 2

.PHONY: help install demo ingest run test bench evaluate lint clean browser

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-22s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,fast]'
	touch $(STAMP)

install: $(STAMP)  ## create .venv from nothing and install paintlight with test extras

browser:  ## install Debian's headless chromium for the viewer tests (skipped tests say so if this fails)
	@command -v chromium >/dev/null 2>&1 || { \
	  (apt-get update -qq && apt-get install -y -qq chromium >/dev/null) \
	  || echo "note: chromium could not be installed; browser tests will skip with that reason"; }

demo: $(STAMP)  ## sample collection -> ingest -> run (2 workers) -> query -> relit PNG + chart in demo-output/
	rm -rf $(DEMO_OUT) demo-collection demo-collection.truth
	$(BIN)/workflow synth demo-collection --size 384 288
	$(BIN)/workflow ingest demo-collection --home $(HOME_DIR)
	$(BIN)/workflow run --workers $(WORKERS) --home $(HOME_DIR)
	$(BIN)/catalog list --home $(HOME_DIR)
	$(BIN)/catalog query --home $(HOME_DIR) --where medium = oil
	mkdir -p $(DEMO_OUT)
	# lights in each capture's own convention: the oil's arc rig gives positions in mm, the dome directions
	$(BIN)/catalog render oil --home $(HOME_DIR) --light 350,120,900 -o $(DEMO_OUT)/oil-relit.png
	$(BIN)/catalog render dome --home $(HOME_DIR) --light 0.5,0.3,0.81 -o $(DEMO_OUT)/dome-relit.png
	$(BIN)/workflow evaluate demo-collection --quick -o $(DEMO_OUT)/evaluation
	cp $(DEMO_OUT)/evaluation/psnr_vs_bytes.png $(DEMO_OUT)/chart.png
	@echo "demo done: $(DEMO_OUT)/oil-relit.png, $(DEMO_OUT)/dome-relit.png, $(DEMO_OUT)/chart.png; 'catalog list --home $(HOME_DIR)' shows the assets"

ingest: $(STAMP)  ## validate and tile a collection into zarr: make ingest COLLECTION=path
	$(BIN)/workflow ingest $(COLLECTION) --home $(HOME_DIR)

run: $(STAMP)  ## fit every ingested capture that changed (local Dask cluster, WORKERS=2)
	$(BIN)/workflow run --workers $(WORKERS) --home $(HOME_DIR)

test: $(STAMP) browser  ## the whole test suite (what CI runs)
	$(BIN)/python -m pytest -q

bench: $(STAMP)  ## kernel, pipeline and scale (1-100 MP) benchmarks -> $(BENCH_OUT)/*.json and charts
	$(BIN)/python -m bench.run -o $(BENCH_OUT)

evaluate: $(STAMP)  ## held-out evaluation of every method on the synthetic set and the real captures -> docs/
	$(BIN)/python -m bench.evaluation_record

lint: $(STAMP)  ## ruff
	$(BIN)/ruff check paintlight workflow catalog tests bench

clean:  ## remove the environment and generated output (never $(HOME_DIR))
	rm -rf $(VENV) $(DEMO_OUT) $(BENCH_OUT) demo-collection demo-collection.truth .pytest_cache .ruff_cache build *.egg-info
