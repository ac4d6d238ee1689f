# Every target installs into .venv first (once, and again when pyproject.toml changes): the
# package and what it runs on; `make test` and `make install` add the test tools (extra `dev`).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
OIA := $(VENV)/bin/oia
STAMP := $(VENV)/.installed-stamp
DEV_STAMP := $(VENV)/.installed-dev-stamp

# The built-in synthetic scenes used by the demo (regenerated only if absent): the generator's
# defaults (800/200/300 scenes of 224x384, seed 0), as `oia ablations` makes them; SYNTH_ARGS adds
# `oia data synth` options.
DEMO_DATA ?= data/synthetic
SYNTH_ARGS ?=

export NO_ALBUMENTATIONS_UPDATE := 1

.PHONY: install demo test test-all lint format ui bench bench-gpu ablations paper clean-demo

install: $(DEV_STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $(STAMP)

$(DEV_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[dev]'
	touch $(DEV_STAMP)

$(DEMO_DATA)/train_25k_images_actions.json: | $(STAMP)
	$(OIA) data synth --out $(DEMO_DATA) $(SYNTH_ARGS)

# The demo's detector, pre-trained once on the scenes' boxes (configs/detector/demo.yaml) by the
# demo and kept; the demo says how long each stage took, on which CPU (outputs/demo.json).
DEMO_DETECTOR ?= data/detector/demo.pt

demo: $(STAMP) $(DEMO_DATA)/train_25k_images_actions.json
	$(PY) -m oia_lightning.experiments.demo --data $(DEMO_DATA) --detector $(DEMO_DETECTOR)

test: $(DEV_STAMP)
	$(PY) -m pytest -q

test-all: $(DEV_STAMP)
	$(PY) -m pytest -q -m ''

# ruff's checks and its formatter's verdict (configured in pyproject.toml); `make format` applies both fixes.
lint: $(DEV_STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(DEV_STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

# Where the time goes at 720x1280 (data, cache, training, predict, the suite's detector passes):
# benchmarks/results/latest.json and a table. BENCH_ARGS=--quick for a smoke run.
BENCH_ARGS ?=
bench: $(STAMP)
	$(PY) benchmarks/bench.py $(BENCH_ARGS)

# The same setting on one CUDA card (cache extraction, cached training at batch 32-256 from the
# GPU-held and the memory-mapped cache, predict latency, a 50-epoch fit at BDD-OIA's size):
# benchmarks/results/gpu.json and a table. BENCH_ARGS=--quick: the same code tiny on a CPU.
bench-gpu: $(STAMP)
	$(PY) benchmarks/gpu.py $(BENCH_ARGS)

# make ui [HOST=0.0.0.0] [PORT=5001]: the MLflow UI of this folder's runs (HOST=0.0.0.0 shows it to other machines).
HOST ?= 127.0.0.1
PORT ?= 5000
ui: $(STAMP)
	@echo "MLflow UI on http://$(HOST):$(PORT) (it starts on its GenAI view: switch the toggle at the top left of an experiment to Model training once)"
	$(VENV)/bin/mlflow ui --backend-store-uri sqlite:///mlruns/mlflow.db --default-artifact-root ./mlruns --host $(HOST) --port $(PORT)

# The paper's Tables 3-6 and the project's 7-8 as MLflow runs, then `oia report` (resumable: run
# it again to continue).
#   make ablations [DATA_ROOT=DIR] [SEEDS="0 1 2"] [TABLES="3 4"] [SUITE=name] [EXTRA="cli overrides"]
#                  [DETECTOR=FILE] [EPOCHS=N] [THREADS=N] [JOBS=N] [LAUNCHER=local|submitit-local|slurm]
# Without DATA_ROOT, or on a folder of synthetic scenes: demo scale. EXTRA is appended to every
# run's command line.
SEEDS ?= 0 1 2
TABLES ?=
SUITE ?=
DATA_ROOT ?=
DETECTOR ?=
EPOCHS ?=
THREADS ?=
JOBS ?=
EXTRA ?=
# LAUNCHER=slurm submits each run as a SLURM job through submitit (PARTITION, GPUS per job, TIMEOUT_MIN
# minutes); LAUNCHER=submitit-local runs the same jobs here. The jobs need an MLflow store they reach.
LAUNCHER ?=
PARTITION ?=
GPUS ?=
TIMEOUT_MIN ?=
ablations: $(STAMP) $(if $(DATA_ROOT),,$(DEMO_DATA)/train_25k_images_actions.json)
	$(PY) -m oia_lightning.experiments.ablations $(if $(DATA_ROOT),--data $(DATA_ROOT)) --seeds $(SEEDS) $(if $(SUITE),--suite $(SUITE)) \
	  $(if $(TABLES),--tables $(TABLES)) $(if $(EPOCHS),--epochs $(EPOCHS)) \
	  $(if $(DETECTOR),--detector $(DETECTOR)) $(if $(THREADS),--threads $(THREADS)) $(if $(JOBS),--jobs $(JOBS)) \
	  $(if $(LAUNCHER),--launcher $(LAUNCHER)) $(if $(PARTITION),--partition $(PARTITION)) \
	  $(if $(GPUS),--gpus-per-job $(GPUS)) $(if $(TIMEOUT_MIN),--timeout-min $(TIMEOUT_MIN)) -- $(EXTRA)

# From the downloaded data to the paper's tables (oia_lightning/experiments/pipeline.py), resumable:
#   make paper DATA_ROOT=<BDD-OIA> BDD100K_ROOT=<BDD100K> [DETECTOR=FILE] [SEEDS="0 1 2"] [EPOCHS=N]
#              [JOBS=N] [TABLES="3 4 5 6"] [QUICK=1] [SUITE=name] [DETECTOR_CONFIG=FILE] [DEVICES=N]
#              [STRATEGY=ddp] [PRECISION=bf16-mixed] [LAUNCHER=slurm PARTITION=p GPUS=N TIMEOUT_MIN=M]
#              [EXTRA="cli overrides of every OIA run"]
# DETECTOR skips the pre-training; QUICK=1 is an offline first look (random weights, 1 epoch, 1 seed,
# Table 4 unless TABLES, the first 32 frames of each split at 360x640, 8 detector steps: minutes).
DETECTOR_CONFIG ?=
DEVICES ?=
STRATEGY ?=
PRECISION ?=
paper: $(STAMP)
	$(PY) -m oia_lightning.experiments.pipeline --data $(DATA_ROOT) $(if $(BDD100K_ROOT),--bdd100k $(BDD100K_ROOT)) \
	  $(if $(DETECTOR),--detector $(DETECTOR)) $(if $(filter command line environment,$(origin SEEDS)),--seeds $(SEEDS)) \
	  $(if $(TABLES),--tables $(TABLES)) $(if $(EPOCHS),--epochs $(EPOCHS)) $(if $(JOBS),--jobs $(JOBS)) $(if $(QUICK),--quick) \
	  $(if $(SUITE),--suite $(SUITE)) $(if $(DETECTOR_CONFIG),--detector-config $(DETECTOR_CONFIG)) \
	  $(if $(DEVICES),--devices $(DEVICES)) $(if $(STRATEGY),--strategy $(STRATEGY)) $(if $(PRECISION),--precision $(PRECISION)) \
	  $(if $(LAUNCHER),--launcher $(LAUNCHER)) $(if $(PARTITION),--partition $(PARTITION)) \
	  $(if $(GPUS),--gpus-per-job $(GPUS)) $(if $(TIMEOUT_MIN),--timeout-min $(TIMEOUT_MIN)) -- $(EXTRA)

# The demo's scenes, its pre-trained detector, the detector outputs cached from them and what it wrote.
clean-demo:
	rm -rf $(DEMO_DATA) $(DEMO_DETECTOR) $(DEMO_DETECTOR).json data/cache outputs/demo.json outputs/demo-page outputs/demo-page.jsonl
