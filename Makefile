# The README's commands (demo, test; test-fast, lint in its Contributing). Each creates .venv on first use.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint bench clean

$(STAMP): pyproject.toml
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0  # the CPU wheel; pyproject allows >=2.11,<2.14
	$(BIN)/pip install -q -e ".[test,vmas,pretrained,sweeps,distributed]"
	touch $(STAMP)

# the demo: each world's scripted expert (runs/demo), then the whole pipeline on small defaults (runs/pipeline)
demo: $(STAMP)
	$(BIN)/marl-vlcm demo
	$(BIN)/marl-vlcm pipeline

test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --durations=15

# the suite without its end-to-end runs
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 -m "not slow and not e2e"

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_envs.py

clean:
	rm -rf $(VENV) runs .pytest_cache
