# RiskWorld. `make demo` and `make test` work on a fresh clone: the first target that needs the
# virtual environment creates it. Variables (override on the command line, e.g. `make cache SPEC=...`):
#   PYTHON      interpreter used to create the venv            (python3)
#   VENV        virtual environment folder                      (.venv)
#   TORCH       torch requirement installed before the package  (torch==2.13.0: a local CPU build here)
#   TORCH_INDEX extra pip index for torch, e.g. https://download.pytorch.org/whl/cu128 for CUDA builds
#   SOURCE      dataset adapter of `make extract` / `make cache` (nuscenes): nuscenes, or av2 for
#               Argoverse 2 sensor logs (DATAROOT holding sensor/<split>/<log_id>/, every split
#               folder extracted; a root without a train split, such as the one val log of
#               ../shared/data/av2, needs a codebook: `riskprep build ... --codebook F`, see
#               docs/sources.md), e.g. `make cache SOURCE=av2 DATAROOT=/data/av2`
#   DATAROOT    nuScenes dataroot or AV2 root                   ($(OUT)/synth, the synthetic town)
#   VERSION     nuScenes version folder (SOURCE=nuscenes)       (v1.0-trainval)
#   SPEC        cache spec                                      (cache_specs/mini.toml)
#   OUT         output root for logs, caches, runs              (out)
#   SCENES, DENSITY   synthetic town size and actor density     (16, 0.7)
#   STEPS, LR   training steps per stage, AdamW learning rate   (300, 1e-3: a tiny model trained for
#               minutes; the paper's 1e-4 is `riskworld train`'s default for full-scale runs;
#               `make demo` uses 150 steps unless STEPS is given)
#   EVAL_FLAGS  extra `riskworld eval` options                  (empty; `make demo`: --no-experiments)
#   WORKERS     build workers / DataLoader workers              (2)
#   DEVICE      torch device for train / eval                   (cpu)
#   REPORT      evaluation report folder                        (report)
#   PROFILE     `make repro` profile: cpu (tiny, about an hour on 2 cores) or gpu (paper size) (cpu)
#   NPY_DISABLE_CPU_FEATURES  numpy's AVX-512 features, off so that float bytes agree across x86
#               machines (see below; empty: numpy uses AVX-512)

PYTHON ?= python3
SOURCE ?= nuscenes
VENV ?= .venv
TORCH ?= torch==2.13.0
TORCH_INDEX ?=
OUT ?= out
DATAROOT ?= $(OUT)/synth
VERSION ?= v1.0-trainval
SPEC ?= cache_specs/mini.toml
SCENES ?= 16
DENSITY ?= 0.7
STEPS ?= 300
LR ?= 1e-3
WORKERS ?= 2
DEVICE ?= cpu
REPORT ?= report
RUN ?= $(OUT)/run
PROFILE ?= cpu
EVAL_FLAGS ?=

PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
CACHE = $(OUT)/$$($(VENV)/bin/riskprep spec $(SPEC) --dirname)
# the version SOURCE extracts: VERSION for nuScenes, every split folder (av2-sensor) for AV2
SOURCE_VERSION = $(if $(filter av2,$(SOURCE)),av2-sensor,$(VERSION))
export NUMBA_CACHE_DIR ?= $(CURDIR)/.cache/numba
# numpy's AVX-512 kernels (SVML sin, cos, arctan2, ...) round differently from its AVX2 ones, so a
# cache built on an AVX-512 machine would differ from one built elsewhere in the last bits of its
# float arrays (and fail the golden digests of tests/test_content_version.py). Every target runs
# numpy on the same code path on every x86-64 machine; unset it (`make ... NPY_DISABLE_CPU_FEATURES=`)
# to let numpy use AVX-512.
export NPY_DISABLE_CPU_FEATURES ?= AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR
export PYTHONUNBUFFERED := 1

.PHONY: help install lint test test-fast demo demo-camera synth extract cache train eval bench repro clean

help:
	@echo "make demo | demo-camera | test | test-fast | lint | synth | extract | cache | train | eval | bench | bench-report | bench-scale | repro | pdms-tables | gpu-check | install | clean   (see README.md and docs/)"

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH)" $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX) --extra-index-url https://pypi.org/simple)
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/ruff check .

# The whole suite on two pytest-xdist workers; module fixtures of a group are built in one worker.
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup

# The quick loop: without the tests marked slow, ddp or real_data (markers in pyproject.toml).
test-fast: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup -m "not slow and not ddp and not real_data"

$(OUT)/synth/$(VERSION)/scene.json: | $(STAMP)
	$(VENV)/bin/riskprep synth --out $(OUT)/synth --scenes $(SCENES) --density $(DENSITY) --version $(VERSION)

synth: $(OUT)/synth/$(VERSION)/scene.json

extract: $(STAMP) $(if $(filter $(DATAROOT),$(OUT)/synth),synth)
	$(VENV)/bin/riskprep extract --source $(SOURCE) --dataroot $(DATAROOT) $(if $(filter av2,$(SOURCE)),,--version $(VERSION)) --out $(OUT)/logs/$(notdir $(DATAROOT))-$(SOURCE_VERSION)

cache: $(STAMP) $(if $(filter $(DATAROOT),$(OUT)/synth),synth)
	$(VENV)/bin/riskprep build --spec $(SPEC) --source $(SOURCE) --dataroot $(DATAROOT) --version $(SOURCE_VERSION) --out $(OUT) --workers $(WORKERS)

train: $(STAMP)
	$(VENV)/bin/riskworld train --cache $(CACHE) --stage all --steps $(STEPS) --lr $(LR) --out $(RUN) --workers $(WORKERS) --device $(DEVICE) --resume

eval: $(STAMP)
	$(VENV)/bin/riskworld eval --cache $(CACHE) --ckpt $(RUN)/model.pt --out $(REPORT) --device $(DEVICE) $(EVAL_FLAGS)

# The demo's short schedule (about 6 minutes on 2 cores after the install): STEPS per stage and an
# evaluation without the temporal-order and K-scaling experiments. The command line wins:
# `make demo STEPS=300 EVAL_FLAGS=` is the full-length demo.
demo: STEPS = 150
demo: EVAL_FLAGS = --no-experiments
demo: cache
	$(VENV)/bin/riskprep inspect $(CACHE)
	mkdir -p $(REPORT)
	$(VENV)/bin/riskprep render $(CACHE) --index 0 --out $(REPORT)/cache_sample.png
	$(VENV)/bin/riskworld train --cache $(CACHE) --stage all --steps $(STEPS) --lr $(LR) --out $(RUN) --workers $(WORKERS) --device $(DEVICE) --resume
	$(VENV)/bin/riskworld eval --cache $(CACHE) --ckpt $(RUN)/model.pt --out $(REPORT) --device $(DEVICE) $(EVAL_FLAGS)
	@echo "report: $(REPORT)/report.md"

# The camera demo: the synthetic town with its six cameras, one cache, a risk-only model and a
# camera model trained on the same schedule, both evaluated with Table II's RiskExpert switches,
# side by side in $(CAMERA_REPORT)/compare.md (about 10 minutes on 2 CPU cores).
CAMERA_OUT ?= $(OUT)/camera
CAMERA_REPORT ?= report-camera
CAMERA_STEPS ?= 120
CAMERA_BATCH ?= 8
CAMERA_SIZE ?= 192x64
CAMERA_RENDER ?= 192x108
CAMERA_CACHE = $(CAMERA_OUT)/$$($(VENV)/bin/riskprep spec $(SPEC) --dirname)
CAMERA_TRAIN = --cache $(CAMERA_CACHE) --stage all --steps $(CAMERA_STEPS) --batch $(CAMERA_BATCH) --lr $(LR) --workers $(WORKERS) --device $(DEVICE) --resume --no-progress
CAMERA_EVAL = --cache $(CAMERA_CACHE) --device $(DEVICE) --no-experiments
.PHONY: demo-camera
demo-camera: $(STAMP)
	test -f $(CAMERA_OUT)/synth/$(VERSION)/scene.json || $(VENV)/bin/riskprep synth --out $(CAMERA_OUT)/synth --scenes $(SCENES) --density $(DENSITY) --version $(VERSION) --cameras --camera-size $(CAMERA_RENDER)
	$(VENV)/bin/riskprep build --dataroot $(CAMERA_OUT)/synth --version $(VERSION) --spec $(SPEC) --out $(CAMERA_OUT) --workers $(WORKERS)
	$(VENV)/bin/riskworld train $(CAMERA_TRAIN) --out $(CAMERA_OUT)/run-risk
	$(VENV)/bin/riskworld train $(CAMERA_TRAIN) --out $(CAMERA_OUT)/run-camera --visual camera --camera-root $(CAMERA_OUT)/synth --camera-size $(CAMERA_SIZE)
	$(VENV)/bin/riskworld eval $(CAMERA_EVAL) --ckpt $(CAMERA_OUT)/run-risk/model.pt --out $(CAMERA_REPORT)/risk
	$(VENV)/bin/riskworld eval $(CAMERA_EVAL) --ckpt $(CAMERA_OUT)/run-camera/model.pt --out $(CAMERA_REPORT)/camera --visual camera --camera-root $(CAMERA_OUT)/synth
	$(VENV)/bin/riskworld compare risk=$(CAMERA_REPORT)/risk/report.json camera=$(CAMERA_REPORT)/camera/report.json --out $(CAMERA_REPORT)/compare.md
	@echo "report: $(CAMERA_REPORT)/compare.md"

# a benchmark that fails fails `make bench` (its output still goes through tee); each data benchmark
# runs on both sources (the scripts' default --source both): the synthetic town and a real nuScenes
# v1.0-mini ($RISKWORLD_REAL_MINI, else ../shared/data/nuscenes_mini_real beside the checkout; without
# one, a "skipped" line says so), one JSON line per figure and source; bench_build.py also builds the
# Argoverse 2 root ($RISKWORLD_AV2_ROOT, else ../shared/data/av2; else a "skipped" line)
bench: SHELL := /bin/bash
bench: .SHELLFLAGS := -o pipefail -c
bench: $(STAMP)
	mkdir -p $(OUT)
	$(PY) pipelines/bench_common.py | tee $(OUT)/bench.jsonl
	$(PY) pipelines/bench_extract.py | tee -a $(OUT)/bench.jsonl
	$(PY) pipelines/bench_raster.py | tee -a $(OUT)/bench.jsonl
	$(PY) pipelines/bench_labels.py | tee -a $(OUT)/bench.jsonl
	$(PY) pipelines/bench_build.py | tee -a $(OUT)/bench.jsonl
	$(PY) pipelines/bench_loader.py | tee -a $(OUT)/bench.jsonl
	$(PY) pipelines/bench_cameras.py | tee -a $(OUT)/bench.jsonl
	$(PY) pipelines/bench_model.py | tee -a $(OUT)/bench.jsonl
	$(PY) pipelines/bench_report.py $(OUT)/bench.jsonl

# The benchmark table of docs/benchmarks.md from the last `make bench`: its lines become
# docs/results/bench.jsonl
.PHONY: bench-report
bench-report: $(STAMP)
	mkdir -p docs/results
	cp $(OUT)/bench.jsonl docs/results/bench.jsonl
	$(PY) pipelines/bench_report.py docs/results/bench.jsonl --write docs/benchmarks.md

repro: $(STAMP)
	$(VENV)/bin/riskworld repro --profile $(PROFILE) --out $(OUT)/repro-$(PROFILE) --report $(REPORT) --device $(DEVICE)

# Cost against scale: synthetic towns of SCALE_SCENES scenes (850 is nuScenes trainval's size)
# through every step; the run and its log-log plot go to docs/results/ (about an hour on 2 cores)
SCALE_SCENES ?= 50,200,850
.PHONY: bench-scale
bench-scale: $(STAMP)
	$(PY) pipelines/bench_scale.py --scenes $(SCALE_SCENES) --out $(OUT)/scale --jsonl docs/results/scale.jsonl --plot docs/results/scale.png

# One device check (riskworld gpu-check): the paper-size model on a GPU, the tiny one on a CPU
# (GPU_DEVICE: auto, the default, takes a GPU where torch sees one; or cuda, cpu); JSON lines into
# $(OUT)/gpu-check/gpu.jsonl (commit a GPU run as docs/results/gpu.jsonl)
.PHONY: gpu-check
gpu-check: GPU_DEVICE ?= auto
gpu-check: $(STAMP)
	$(VENV)/bin/riskworld gpu-check --out $(OUT)/gpu-check --device $(GPU_DEVICE)

# The PDM-score tables of the README: every reference planner and RiskWorld of the `make repro` run
# in $(OUT)/repro-$(PROFILE), on its synthetic town and on the real reference mini dataroot
# (pipelines/pdms_report.py; RISKWORLD_REAL_MINI, else ../shared/data/nuscenes_mini_real)
.PHONY: pdms-tables
pdms-tables: $(STAMP)
	$(PY) pipelines/pdms_report.py score --repro $(OUT)/repro-$(PROFILE) --out $(OUT)/pdms
	$(PY) pipelines/pdms_report.py render docs/results/pdms-*.json --write README.md

clean:
	rm -rf $(OUT) $(REPORT) $(CAMERA_REPORT) .cache .pytest_cache
