# Every target installs into .venv first (once, and again when pyproject.toml changes).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
OIA := $(VENV)/bin/oia
STAMP := $(VENV)/.installed-stamp

# The built-in synthetic scenes used by the demo (regenerated only if absent).
DEMO_DATA ?= data/synthetic
SYNTH_ARGS ?= --train 800 --val 200 --test 300 --height 224 --width 384 --seed 0

export NO_ALBUMENTATIONS_UPDATE := 1

.PHONY: install demo test test-all ui bench ablations clean-demo

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

$(DEMO_DATA)/train_25k_images_actions.json: | $(STAMP)
	$(OIA) data synth --out $(DEMO_DATA) $(SYNTH_ARGS)

demo: $(STAMP) $(DEMO_DATA)/train_25k_images_actions.json
	$(PY) -m oia_lightning.demo --data $(DEMO_DATA)

test: $(STAMP)
	$(PY) -m pytest -q

test-all: $(STAMP)
	$(PY) -m pytest -q -m ''

ui: $(STAMP)
	$(VENV)/bin/mlflow ui --backend-store-uri sqlite:///mlruns/mlflow.db --default-artifact-root ./mlruns

clean-demo:
	rm -rf $(DEMO_DATA)
