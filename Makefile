# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The tests and `make sumo-demo` also need Eclipse SUMO (the `sumo` extra) and the road network
# readers and map matcher (the `roads` extra); `make demo` does not.
SUMO_STAMP := $(VENV)/.installed-sumo
# The tests also need Apache Spark (the `spark` extra, for `cabbie ingest --engine spark`; pyspark
# builds from its source package in about 2 minutes) and Java 17+ (.ci/run installs it).
TEST_STAMP := $(VENV)/.installed-test

.PHONY: demo headline test lint bench fuzz sf sumo-demo roads-demo clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

$(SUMO_STAMP): $(STAMP)
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev,sumo,roads]'
	touch $(SUMO_STAMP)

$(TEST_STAMP): $(SUMO_STAMP)
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev,sumo,roads,spark]'
	touch $(TEST_STAMP)

# The main job (docs/results.md has its time), then the README's headline from its results
# (tests/test_headline.py checks the README against tests/data/demo-headline.json, written here).
demo: $(STAMP)
	$(BIN)/cabbie demo --out runs/demo
	$(BIN)/python -m cabbie.evaluation.headline runs/demo/report/results.json
	@echo "next: cabbie serve --run runs/demo, then open http://127.0.0.1:8000/"

headline: $(STAMP)
	$(BIN)/python -m cabbie.evaluation.headline runs/demo/report/results.json

test: $(TEST_STAMP)
	$(BIN)/ruff check src tests bench
	$(BIN)/mypy
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check src tests bench
	$(BIN)/ruff format --check src tests bench
	$(BIN)/mypy

# tests/fuzz with 10x the examples `make test` runs (new draws each run), and the SIGKILL tests
# of ingest, forecast and train at 3 seeded points each (minutes).
fuzz: $(STAMP)
	CABBIE_FUZZ=long CABBIE_CRASH_KILLS=3 $(BIN)/pytest -q tests/fuzz tests/test_crash_safety.py

# San Francisco (Cabspotting, ../shared/data): every 9th cab (name order, from the 5th) is held
# out; the run is ingested from the others, the held-out cabs are scored with --test-input.
# SF_PRESET=fast (the default: 9 VINs x 1 seed, about 27 min on one core) or real (10 VINs x 3
# seeds, the forecasters' default presets: hours).
CABS ?= ../shared/data/cabspotting-sf/cabspottingdata
SF_PRESET ?= fast
# $(call hold_out,DIR): links to the cabs' files in DIR/train and DIR/held-out (every 9th cab).
hold_out = rm -rf $(1) && mkdir -p $(1)/train $(1)/held-out && \
	i=0; for f in $$(LC_ALL=C ls -d $(CABS)/new_*.txt*); do \
	  if [ $$((i % 9)) -eq 4 ]; then d=held-out; else d=train; fi; \
	  ln -s "$$(realpath $$f)" $(1)/$$d/; i=$$((i + 1)); done
sf: $(STAMP)
	$(call hold_out,runs/sf-input)
	$(BIN)/cabbie ingest runs/sf-input/train --format cabspotting --out runs/sf --bbox sf \
	  --holidays 2008-05-26
	$(BIN)/cabbie experiment --run runs/sf --preset $(SF_PRESET)
	$(BIN)/cabbie evaluate --run runs/sf --test-input runs/sf-input/held-out

# A smaller SUMO city end to end through the normal stages: scenario -> ingest (in `simulate
# sumo`) -> forecasts -> the soft planner's LSTM-VIN -> MaxEnt IRL -> evaluation and report ->
# the closed loop (`cabbie loop`: both driven back into SUMO at 1-50% of the traffic against
# SUMO's own routing, on the first test day, one seed) and its report. 8 min 28 s from scratch
# on this 2-core machine with nothing else running (28 min on a core shared with two other
# jobs; docs/results.md).
SUMO_RUN ?= runs/sumo-demo
sumo-demo: $(SUMO_STAMP)
	$(BIN)/cabbie simulate sumo --out $(SUMO_RUN) --days 12 --background 36000 --fares 2000
	$(BIN)/cabbie forecast --run $(SUMO_RUN) --model ha,lstm
	$(BIN)/cabbie train --run $(SUMO_RUN) --model double --forecast lstm --planner soft \
	  --preset demo
	$(BIN)/cabbie maxent --run $(SUMO_RUN)
	$(BIN)/cabbie evaluate --run $(SUMO_RUN)
	$(BIN)/cabbie loop --run $(SUMO_RUN) --router vin,maxent-irl --days 1 --seeds 1
	@echo "sumo-demo: reports in $(SUMO_RUN)/report/report.html and $(SUMO_RUN)/report/loop.html"

# The road version end to end (issue 26): a small spider city (8 arms x 5 rings, 144 edges,
# 08-11 cut from 10 weekdays of 21,000 background vehicles and 1,500 fares), matched onto its
# own roads, HA edge forecast, the graph VIN and MaxEnt IRL on edges trained on the fastest
# routes of past trips, evaluated on roads, then driven in SUMO's closed loop against SUMO's
# own routing (docs/results.md: 12 min 20 s at load 7-8).
ROADS_RUN ?= runs/roads-demo
roads-demo: $(SUMO_STAMP)
	$(BIN)/cabbie simulate sumo --out $(ROADS_RUN) --days 10 --spider 8x5 --hours 8-11 \
	  --background 21000 --fares 1500
	$(BIN)/cabbie match --run $(ROADS_RUN)
	$(BIN)/cabbie forecast --run $(ROADS_RUN) --network roads --model ha
	$(BIN)/cabbie train --run $(ROADS_RUN) --network roads --forecast ha --demos hindsight \
	  --epochs 2
	$(BIN)/cabbie train --run $(ROADS_RUN) --network roads --forecast none --demos hindsight \
	  --epochs 2
	$(BIN)/cabbie maxent --run $(ROADS_RUN) --network roads --demos hindsight --epochs 2
	$(BIN)/cabbie evaluate --run $(ROADS_RUN) --network roads
	$(BIN)/cabbie loop --run $(ROADS_RUN) --network roads \
	  --router dijkstra,maxent-irl-td,ha-vin-td,vin-td --share 5,20 --seeds 1 --days 1 \
	  --window 9-10.5
	@echo "roads-demo: reports in $(ROADS_RUN)/roads/report/report.md and" \
	  "$(ROADS_RUN)/report/loop-roads.html"

bench: $(STAMP)
	$(BIN)/python bench/ingest.py
	$(BIN)/python bench/forecast.py
	$(BIN)/python bench/vin.py
	$(BIN)/python bench/serve.py

clean:
	rm -rf $(VENV) runs
