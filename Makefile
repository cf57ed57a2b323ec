# RiskWorld. `make demo` and `make test` work on a fresh clone: the first target that needs the
# virtual environment creates it. Variables (override on the command line, e.g. `make cache SPEC=...`):
#   PYTHON      interpreter used to create the venv            (python3)
#   VENV        virtual environment folder                      (.venv)
#   TORCH       torch requirement installed before the package  (torch==2.13.0: a local CPU build here)
#   TORCH_INDEX extra pip index for torch, e.g. https://download.pytorch.org/whl/cu128 for CUDA builds
#   DATAROOT    nuScenes dataroot                               (out/synth, the synthetic town)
#   VERSION     nuScenes version folder                         (v1.0-trainval)
#   SPEC        cache spec                                      (cache_specs/mini.toml)
#   OUT         output root for logs, caches, runs, reports     (out)

PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch==2.13.0
TORCH_INDEX ?=
DATAROOT ?= $(OUT)/synth
VERSION ?= v1.0-trainval
SPEC ?= cache_specs/mini.toml
OUT ?= out
SCENES ?= 8
DENSITY ?= 0.5

PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export NUMBA_CACHE_DIR ?= $(CURDIR)/.cache/numba
export PYTHONUNBUFFERED := 1

.PHONY: install test demo synth extract bench clean help

help:
	@echo "make demo | test | synth | extract | bench | install | clean   (see README.md)"

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH)" $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX) --extra-index-url https://pypi.org/simple)
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

synth: $(STAMP)
	$(VENV)/bin/riskprep synth --out $(OUT)/synth --scenes $(SCENES) --density $(DENSITY) --version $(VERSION)

extract: $(STAMP)
	$(VENV)/bin/riskprep extract --dataroot $(DATAROOT) --version $(VERSION) --out $(OUT)/logs/$(notdir $(DATAROOT))-$(VERSION)

demo: synth
	$(VENV)/bin/riskprep extract --dataroot $(OUT)/synth --version $(VERSION) --out $(OUT)/logs/synth-$(VERSION)

bench: $(STAMP)
	$(PY) pipelines/bench_extract.py

clean:
	rm -rf $(OUT) .cache .pytest_cache
