# Two commands set everything up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# CPU build by default; set TORCH_SPEC (e.g. TORCH_SPEC="torch==2.13.0+cu126") to bring another.
TORCH_SPEC ?= torch==2.13.0
# bullet-safety-gym pins gymnasium~=0.28 which conflicts with stable-baselines3; see README.
BULLET_SPEC ?= bullet-safety-gym==1.4.0
STAMP := $(VENV)/.installed

.PHONY: install demo test test-slow lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	@$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install -q "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q -e ".[dev]"
	$(BIN)/python -m pip install -q --no-deps "$(BULLET_SPEC)"
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m geodt study run studies/demo.yaml

# --durations: the slowest tests, to keep the suite within its 15 minutes on 2 cores.
test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=15

# The checks kept out of `make test` (two-process DDP training, many interrupted writes).
test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

# The package's modules for the type checker. The folders install as `geodt` (pyproject.toml's
# package-dir), so mypy reads them through .typecheck/geodt, a link to this folder that lives
# only while mypy runs (tools that follow links would loop in it).
TYPED := cli.py __main__.py core collect dataset train evaluate report study

lint: $(STAMP)
	$(BIN)/ruff check .
	@mkdir -p .typecheck && ln -sfn .. .typecheck/geodt
	@cd .typecheck && MYPYPATH=. ../$(BIN)/mypy --cache-dir ../.mypy_cache \
	  $(addprefix geodt/,$(TYPED)); status=$$?; cd .. && rm -rf .typecheck; exit $$status

bench: $(STAMP)
	$(BIN)/python benchmarks/dataset_bench.py
	$(BIN)/python benchmarks/collect_bench.py
	$(BIN)/python benchmarks/train_bench.py
	$(BIN)/python benchmarks/eval_bench.py

clean:
	rm -rf $(VENV) runs/demo
