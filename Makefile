# Make is the driver only: the cache logic lives in `cari` (DESIGN.md §5).
ENV     ?= hopper-medium
PROFILE ?= smoke
METHOD  ?= cari
SEED    ?= 0
SET     ?=
CARGO   ?= cargo
BIN     := target/release/cari
PY      := .venv/bin/python

.PHONY: setup build pipeline status data test lint bench clean-runs help

help:
	@echo "make pipeline ENV=hopper-medium [METHOD=cari|romi|fomi|bcq] [PROFILE=smoke|local|paper] [SEED=0]"
	@echo "make status   ENV=...                                                   - what is up to date, and why not"
	@echo "make data     [PROFILE=...]                                             - datasets of all 8 variants x 2 dynamics"
	@echo "make test                                                               - all tests"
	@echo "make bench                                                              - benchmarks beside the references"

setup:
	@bash scripts/setup.sh

build: setup
	$(CARGO) build --release --locked

pipeline: build
	$(BIN) pipeline --env $(ENV) --method $(METHOD) --profile $(PROFILE) --seed $(SEED) $(foreach s,$(SET),--set $(s))

# Every env variant's datasets (target + source, generated, converted, mixed) at a profile.
VARIANTS := $(foreach e,hopper walker2d,$(foreach l,random medium medium-replay medium-expert,$(e)-$(l)))
data: build
	@for v in $(VARIANTS); do $(BIN) pipeline --env $$v --method bcq --profile $(PROFILE) --seed $(SEED) --until mix || exit 1; done

status: build
	$(BIN) status --env $(ENV) --method $(METHOD) --profile $(PROFILE) --seed $(SEED) $(foreach s,$(SET),--set $(s))

test: setup
	$(CARGO) fmt --check
	$(CARGO) clippy --release --locked --all-targets -- -D warnings
	$(CARGO) test --release --locked

lint: setup
	$(CARGO) fmt --check
	$(CARGO) clippy --release --all-targets -- -D warnings

bench: build
	bash benches/run.sh

clean-runs:
	rm -rf data/runs
