# One-line entry points of the README: `make demo` (the main job), `make test` (the suite) and
# `make check` (what CI runs: lint + typecheck + test).
# Both create the virtual environment on first use. Variables:
#   VENV         where the environment lives (default .venv)
#   PYTHON       interpreter that creates it (default python3)
#   TORCH        torch requirement installed first when the venv has none (default torch==2.13.0)
#   TORCH_INDEX  wheel index for that install, e.g. PyTorch's CPU index (default: pip's own)
VENV ?= .venv
PYTHON ?= python3
TORCH ?= torch==2.13.0
TORCH_INDEX ?=
BIN := $(VENV)/bin
STAMP := $(VENV)/.gce-installed

.PHONY: install demo example-eval test lint typecheck check

install: $(STAMP)

$(STAMP): pyproject.toml plugins/gce-plugin-example/pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -c "import torch" 2>/dev/null || \
		$(BIN)/python -m pip install $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX)) "$(TORCH)"
	$(BIN)/python -m pip install -e ".[dev]" -e plugins/gce-plugin-example
	touch $(STAMP)

# The embedded default: SynthCat generated if absent, all four stages on CPU, test table printed
demo: install
	$(BIN)/gce fit recipes/synthcat.yaml

# Score the shipped example result set with the HouseCat6D protocol (seconds)
example-eval: install
	$(BIN)/gce evaluate examples/results/housecat6d --protocol housecat6d --out runs/example-eval

test: install
	WANDB_MODE=disabled $(BIN)/python -m pytest tests plugins/gce-plugin-example/tests

lint: install
	$(BIN)/ruff check gce tests tools plugins
	$(BIN)/ruff format --check gce tests tools plugins

# mypy --check-untyped-defs on gce/ (settings in pyproject.toml [tool.mypy])
typecheck: install
	$(BIN)/mypy --check-untyped-defs gce

# CI's command: lint, format check, type check, then the suite
check: lint typecheck test
