# `make run`: set up a virtual environment and run the main job (CPU by default).
# `make test`: set up the same environment and run the test suite.
# `make mutate`: mutation testing of the numerics (bench/mutation/REPORT.md); MUTANTS sites per module.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# the main job's dependencies, and the test suite's on top of them (make run does not install pytest, Ray,
# gymnasium or SB3: 26 s of a fresh machine's set-up)
STAMP := $(VENV)/.installed
DEV_STAMP := $(VENV)/.installed-dev

# Mutation sites sampled per module by `make mutate` (0: every site; the sample is seeded, deterministic)
MUTANTS ?= 6

.PHONY: run test bench lint mutate clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned: the local CPU wheel (a looser pin downloads a multi-GB CUDA build)
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e .
	touch $(STAMP)

$(DEV_STAMP): $(STAMP)
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(DEV_STAMP)

run: $(STAMP)
	$(BIN)/tisim experiment seed

test: $(DEV_STAMP)
	$(BIN)/ruff check tisim tests bench training
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

bench: $(STAMP)
	$(BIN)/python bench/kernel.py
	$(BIN)/python bench/closed_loop.py
	$(BIN)/python bench/generate.py
	$(BIN)/python bench/kernel_vs_operator.py

# Not part of `make test`: one mutant at a time, tens of minutes on 2 cores (bench/mutation/run.py)
mutate: $(DEV_STAMP)
	$(BIN)/python -m pip install -q -e '.[dev,mutate]'
	nice -n 19 $(BIN)/python bench/mutation/run.py --per-module $(MUTANTS)

lint: $(DEV_STAMP)
	$(BIN)/ruff check tisim tests bench training

clean:
	rm -rf $(VENV)
