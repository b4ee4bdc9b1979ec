# Two entry points on a fresh machine: `make run` (main job: a short PDDM training run) and
# `make test` (whole suite). `make demo` writes scripted rollout videos of the four tasks.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl

.PHONY: venv run demo test lint bench

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	# The CPU wheel of torch first: an unpinned resolve would fetch a CUDA build.
	$(PY) -m pip install "torch==2.13.0"
	$(PY) -m pip install -e ".[dev,ray]"
	touch $@

venv: $(VENV)/.installed

run: venv
	$(PY) recipes/train.py +task=valve profile=demo

demo: venv
	$(PY) recipes/demo.py

test: venv
	$(PY) -m pytest -q

lint: venv
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

bench: venv
	$(PY) benchmarks/env_step.py
