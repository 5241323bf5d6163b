# Make is the driver only: the cache logic lives in `cari` (DESIGN.md §5).
ENV     ?= hopper-medium
PROFILE ?= smoke
METHOD  ?= cari
SEED    ?= 0
SET     ?=
LEARNER ?=
FIDELITY ?=
CARGO   ?= cargo
# A CI run builds a clean clone once: incremental bookkeeping costs it 20-40 s (2 cores, measured
# 2026-12-21: the cari crates 2m12 -> 1m51) and a fresh target dir never reuses it.
ifneq ($(filter true 1,$(CI)),)
export CARGO_INCREMENTAL ?= 0
endif
BIN     := target/release/cari
# The GPU backend (`cari::nn::gpu`, wgpu) is built into the binary and tested by `make test`;
# FEATURES= builds without it (2 min less on 2 cores; `cari devices` then says so).
FEATURES ?= gpu
CARGO_FEATURES := $(if $(FEATURES),--features $(FEATURES))
# A CI clone compiles the wgpu stack once, for lavapipe-run tests: at opt-level 0 it takes half
# the CPU (2026-12-21: 257 -> 139 CPU-s), and its speed there does not matter. Local and release
# builds keep opt-level 3 (wgpu-core's per-dispatch work is what a real GPU waits on).
CI_WGPU_O0 := $(foreach p,naga ash wgpu-core wgpu-hal wgpu,--config 'profile.release.package.$(p).opt-level=0')
# The Parquet/Arrow crates are CI's critical path at opt-level 3 (arrow-select 170 s, then parquet
# 171 s, before the cari crates can start); tests write kilobytes of Parquet, so opt-level 1 is
# plenty there. Measured 2026-12-21, fresh `cargo test --release --no-run`, CI flags, 2 cores:
# 12m07 (1324 CPU-s) -> 7m20 (800 CPU-s) together with dropping `image` and `regex` from the graph.
CI_ARROW_O1 := $(foreach p,parquet arrow-select arrow-cmp arrow-array arrow-data arrow-ipc arrow-schema arrow-buffer zstd-sys,--config 'profile.release.package.$(p).opt-level=1')
# The GPU kernels' tests run on lavapipe where no GPU is (scripts/setup.sh unpacks it): the Vulkan
# loader is told of that driver beside the system's (VK_ADD_DRIVER_FILES, so a real GPU stays
# visible and preferred), and finds the unpacked loader where the system has none.
LVP     := $(CURDIR)/third_party/lavapipe
export VK_ADD_DRIVER_FILES := $(LVP)/lvp_icd.json$(if $(VK_ADD_DRIVER_FILES),:$(VK_ADD_DRIVER_FILES))
export LD_LIBRARY_PATH := $(if $(LD_LIBRARY_PATH),$(LD_LIBRARY_PATH):)$(LVP)/usr/lib/x86_64-linux-gnu
PY      := .venv/bin/python

.PHONY: setup build pipeline status data table heldout report ablation-horizon behavior test lint bench clean-runs help
SEEDS   ?= 5
JOBS    ?=
ENVS    ?=
METHODS ?=
LEARNERS ?=
ROBUSTNESS ?=

help:
	@echo "make pipeline ENV=hopper-medium [METHOD=cari|romi|fomi|cabi|bmil|dara|bcq] [PROFILE=smoke|local|long|paper] [SEED=0] [LEARNER=td3bc|iql] [FIDELITY=cdg|paper-text] [ROBUSTNESS=default|GRID.toml]"
	@echo "make status   ENV=...                                                   - what is up to date, and why not"
	@echo "make data     [PROFILE=...]                                             - datasets of all 8 variants x 2 dynamics"
	@echo "make table    [PROFILE=smoke] [SEEDS=5] [JOBS=] [ENVS=a,b] [METHODS=a,b] [LEARNERS=bcq,td3bc,iql] [ROBUSTNESS=default] [FIDELITY=cdg|paper-text] [PLAN=1 [SCALE_FROM=local]] - the Table 1 study + report/ (PLAN=1: what is left and its cost, runs nothing; SCALE_FROM: cost never-run stages from another profile's)"
	@echo "make heldout  [JOBS=] [FIDELITY=cdg|paper-text] [PLAN=1]                 - issue 27's held-out study (local, hopper-medium: trained on torso x1.5 + x3, scored over the default grid)"
	@echo "make report   [PROFILE=smoke] [SET='k=v ...']                            - report/ from finished cells (SET: the overrides they ran with)"
	@echo "make ablation-horizon [PROFILE=smoke] [SEEDS=5] [HORIZONS=1,3,5] [JOBS=] [PLAN=1] - ROMI vs CARI over rollout horizons (Figure 5; default 1..10)"
	@echo "make behavior ROBOT=hopper [DYN=original|shifted] [STEPS=1000000]        - train (or resume) a SAC behaviour policy"
	@echo "make test                                                               - all tests (the GPU kernels' on lavapipe where no GPU is; CARI_NO_GPU_TEST=1 skips them)"
	@echo "make build [FEATURES=]                                                  - the binary (FEATURES= leaves the GPU backend out; \`cari devices\` lists adapters)"
	@echo "make bench                                                              - benchmarks beside the references"

setup:
	@bash scripts/setup.sh

build: setup
	$(CARGO) build --release --locked $(CARGO_FEATURES)

pipeline: build
	$(BIN) pipeline --env $(ENV) --method $(METHOD) --profile $(PROFILE) --seed $(SEED) $(if $(LEARNER),--learner $(LEARNER)) $(if $(FIDELITY),--fidelity $(FIDELITY)) $(if $(ROBUSTNESS),--robustness $(ROBUSTNESS)) $(foreach s,$(SET),--set $(s))

# Every env variant's datasets (target + source, generated, converted, mixed) at a profile.
VARIANTS := $(foreach e,hopper walker2d,$(foreach l,random medium medium-replay medium-expert,$(e)-$(l)))
data: build
	@for v in $(VARIANTS); do $(BIN) pipeline --env $$v --method bcq --profile $(PROFILE) --seed $(SEED) --until mix || exit 1; done

# The study grid (8 variants x 7 methods x SEEDS) at PROFILE; every cell cached, so it resumes.
# Issue 27's held-out study: trained on the original 10 % + torso x1.5 and x3, scored over the
# default grid (x0.75 and x2 held out); `make report PROFILE=local` then has its table.
HELDOUT_SET := source.shifts=[{body_mass={torso=1.5}},{body_mass={torso=3.0}}] data.behavior_fallback="target"
heldout: build
	$(BIN) study --profile local --seeds 2 --variants hopper-medium --methods bcq,romi,cari,cari-history \
	  --robustness default $(foreach s,$(HELDOUT_SET),--set '$(s)') $(if $(JOBS),--jobs $(JOBS)) \
	  $(if $(FIDELITY),--fidelity $(FIDELITY)) $(if $(PLAN),--plan)

table: build
	$(BIN) study --profile $(PROFILE) --seeds $(SEEDS) $(if $(JOBS),--jobs $(JOBS)) $(if $(FIDELITY),--fidelity $(FIDELITY)) \
	  $(if $(ENVS),--variants $(ENVS)) $(if $(METHODS),--methods $(METHODS)) $(if $(LEARNERS),--learners $(LEARNERS)) \
	  $(if $(ROBUSTNESS),--robustness $(ROBUSTNESS)) $(foreach s,$(SET),--set $(s)) $(if $(PLAN),--plan) \
	  $(if $(SCALE_FROM),--scale-from $(SCALE_FROM))

report: build
	$(BIN) report --profile $(PROFILE) $(foreach s,$(SET),--set $(s))

# Paper Figure 5: ROMI vs CARI on walker2d-medium at each rollout horizon, one study whose cells
# are tagged h<N> (they share each seed's data and model fits); PLAN=1 prints what is left and its
# cost, JOBS= runs cells side by side, and the study writes the report with the ablation table.
HORIZONS ?= 1,2,3,4,5,6,7,8,9,10
ablation-horizon: build
	$(BIN) study --profile $(PROFILE) --seeds $(SEEDS) --variants walker2d-medium --methods romi,cari \
	  --horizons $(HORIZONS) $(if $(JOBS),--jobs $(JOBS)) $(if $(FIDELITY),--fidelity $(FIDELITY)) \
	  $(foreach s,$(SET),--set $(s)) $(if $(PLAN),--plan) $(if $(SCALE_FROM),--scale-from $(SCALE_FROM))

ROBOT ?= hopper
DYN   ?= original
STEPS ?= 1000000
behavior: build
	$(BIN) behavior train --env $(ROBOT) --dynamics $(DYN) --steps $(STEPS)

status: build
	$(BIN) status --env $(ENV) --method $(METHOD) --profile $(PROFILE) --seed $(SEED) $(if $(LEARNER),--learner $(LEARNER)) $(if $(FIDELITY),--fidelity $(FIDELITY)) $(foreach s,$(SET),--set $(s))

# Locally, clippy's check build and the release build are cached apart, so after an edit each
# redoes only the cari crates. A clean CI clone has nothing cached: there the lints run inside the
# release build itself (clippy-driver as the workspace's rustc wrapper, as `cargo clippy` sets it
# up, with the same `-D warnings`) instead of first checking every dependency a second time.
# Same targets as `clippy --all-targets` (lib, bin, tests; no benches or examples exist).
test: setup
	$(CARGO) fmt --check
ifneq ($(filter true 1,$(CI)),)
	@driver="$$(rustup which clippy-driver 2>/dev/null || command -v clippy-driver)"; \
	[ -x "$$driver" ] || { echo "make test: clippy-driver not found (rustup component add clippy)" >&2; exit 1; }; \
	echo "lint + build + test in one pass: RUSTC_WORKSPACE_WRAPPER=$$driver $(CARGO) test --release --locked $(CARGO_FEATURES)"; \
	RUSTC_WORKSPACE_WRAPPER="$$driver" CLIPPY_ARGS='-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__' \
	  $(CARGO) $(CI_WGPU_O0) $(CI_ARROW_O1) test --release --locked $(CARGO_FEATURES)
else
	$(CARGO) clippy --release --locked --all-targets $(CARGO_FEATURES) -- -D warnings
	$(CARGO) test --release --locked $(CARGO_FEATURES)
endif
	$(CARGO) run -q --release --locked --manifest-path tests/gemm-avx2/Cargo.toml --target-dir target/gemm-avx2

lint: setup
	$(CARGO) fmt --check
	$(CARGO) clippy --release --all-targets $(CARGO_FEATURES) -- -D warnings
	$(CARGO) clippy --release --all-targets -- -D warnings

bench: build
	bash benches/run.sh

clean-runs:
	rm -rf data/runs
