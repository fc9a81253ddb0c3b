# defgrasp: `make demo` runs the pipeline on a small built-in configuration; `make test` runs every test.
SHELL := bash
.SHELLFLAGS := -eo pipefail -c
.DELETE_ON_ERROR:
.DEFAULT_GOAL := help

# Build cache and Python environment live outside the clone (shared by clones on this machine),
# so a second build or CI run rebuilds only what changed. Override any of these on the command line.
DEFGRASP_CACHE ?= $(or $(XDG_CACHE_HOME),$(HOME)/.cache)/defgrasp
VENV ?= $(DEFGRASP_CACHE)/venv
CARGO_TARGET_DIR ?= $(DEFGRASP_CACHE)/target
export DEFGRASP_CACHE VENV CARGO_TARGET_DIR
export VIRTUAL_ENV := $(VENV)
export PATH := $(VENV)/bin:$(PATH)
export LIBTORCH_USE_PYTORCH := 1
export OMP_WAIT_POLICY ?= PASSIVE
CARGO ?= cargo
BIN := $(CARGO_TARGET_DIR)/release
STAGES := meshgen antipodal femsim graphify train predict evaluate refine

.PHONY: help setup build test test-unit test-e2e bench bench-meshgen bench-antipodal bench-femsim \
        bench-graphify bench-nn bench-evaluate bench-refine profile-train schemas fmt demo test-slurm

help:
	@echo "make demo    run the whole pipeline on a small built-in configuration (out/demo/REPORT.md)"
	@echo "make demo-fresh  after make demo: Table I of its model on 40 new grasps per object (out/demo/fresh/tables.md)"
	@echo "make demo-ceiling  femsim against itself on the fresh grasps moved by 0.5 mm: the ceiling of any model's τ (out/demo/ceiling/tables.md)"
	@echo "make test    install what is missing, then run every test (unit, torch, end-to-end)"
	@echo "make test-slurm  the Slurm recipe for real on a throwaway one-node cluster, checked against one process (root or sudo)"
	@echo "make setup   install Debian packages and the torch $(or $(TORCH_VERSION),2.13.0) venv ($(VENV))"
	@echo "make build   build every stage binary in release mode (target/release/<stage>)"
	@echo "make bench   run the benchmarks (bench-meshgen, bench-femsim, bench-nn, ...)"
	@echo "make profile-train  after make demo: where one training epoch's CPU time goes, by perf (linux-perf)"
	@echo "make schemas regenerate schemas/ from the table specs in lib/core"
	@echo "make study   Table I (grasp, modulus, object, real levels) and the planning check on the CPU model, under an hour on 2 cores (out/study)"

setup:
	@bash pipelines/setup.sh

build: setup
	$(CARGO) build --release --workspace --bins

# Every test of the workspace (torch crates included), then the end-to-end tests of the binaries,
# then (as root or with sudo) the Slurm recipe on a real one-node cluster.
test: setup
	$(CARGO) test --release --workspace --exclude defgrasp-e2e
	$(CARGO) build --release --workspace --bins
	$(CARGO) test --release -p defgrasp-e2e
	@if [ "$$(id -u)" = 0 ] || sudo -n true 2>/dev/null; then BIN=$(BIN) bash pipelines/slurm/test-slurm.sh; \
	else echo "test: the real Slurm test needs root or sudo: skipped (make test-slurm)"; fi

# The Slurm recipe for real: a throwaway one-node cluster, 4 femsim shards and graphify, compared
# with the single-process run (pipelines/slurm/test-slurm.sh; needs root or sudo).
test-slurm: build
	BIN=$(BIN) bash pipelines/slurm/test-slurm.sh

schemas: setup
	DEFGRASP_UPDATE_SCHEMAS=1 $(CARGO) test --release -p defgrasp-core --test schemas

fmt:
	$(CARGO) fmt --all

bench: bench-meshgen bench-antipodal bench-femsim bench-graphify bench-evaluate bench-nn bench-refine

bench-meshgen: setup
	$(CARGO) bench -p defgrasp-geom --bench meshgen
bench-antipodal: setup
	$(CARGO) bench -p defgrasp-grasp --bench antipodal
bench-femsim: setup
	$(CARGO) bench -p defgrasp-fem --bench femsim
bench-graphify: setup
	$(CARGO) bench -p defgrasp-graph --bench graphify
bench-evaluate: setup
	$(CARGO) bench -p defgrasp-eval --bench evaluate
# with the demo's graphs present (make demo), also the training throughput on them
BENCH_NN_GRAPHS ?= out/demo/graphs.parquet
bench-nn: setup
	$(CARGO) bench -p defgrasp-nn --bench nn -- $(if $(wildcard $(BENCH_NN_GRAPHS)),--train-graphs $(abspath $(BENCH_NN_GRAPHS))) $(BENCH_NN_ARGS)
bench-refine: setup
	$(CARGO) bench -p defgrasp-plan --bench refine

# Where training time goes (perf's software clock, self time summed by kind of work): one epoch
# of 3000 samples on the demo's graphs as the demo trains; PROFILE_TRAIN_ARGS replaces train's
# arguments after the graphs and model folder (keep PROFILE_SAMPLES in step with them).
PROFILE_SAMPLES ?= 3000
PROFILE_TRAIN_ARGS ?= --split-column split_grasp --preset cpu $(if $(DEMO_CONFIG),--config $(DEMO_CONFIG)) \
  --epochs 1 --max-samples $(PROFILE_SAMPLES) \
  --max-val-samples 50 --substeps-per-graph 10 --batch-size 4 --lr-start 2e-3 --lr-end 1e-4 --seed 0 -q
profile-train: build
	rm -rf $(DEMO)/profile-model
	python3 pipelines/profile_train.py --samples $(PROFILE_SAMPLES) -- $(BIN)/train -i $(BENCH_NN_GRAPHS) \
	  --model-dir $(DEMO)/profile-model $(PROFILE_TRAIN_ARGS)

-include pipelines/demo.mk
-include pipelines/paper.mk
