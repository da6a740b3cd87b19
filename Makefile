# The two commands a newcomer runs: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
export DVC_NO_ANALYTICS := 1
export HF_HUB_DISABLE_TELEMETRY := 1
export TOKENIZERS_PARALLELISM := false
# llama-cpp-python builds from source. Its native build for a CPU with AVX-512 and AMX (the Intel Xeon
# of these machines) segfaults on any prompt of more than a few tokens; the portable one (AVX2) works.
# A CMAKE_ARGS of your own (say, -DGGML_CUDA=on) replaces this.
export CMAKE_ARGS ?= -DGGML_NATIVE=OFF

.PHONY: demo test install install-dev wordnet sample repro ui clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# After installing: the environment's own scripts come first on PATH for every process it runs,
# activated or not, so `.venv/bin/dvc repro` finds `.venv/bin/dygenc` (src/dygenc/environment.py).
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -e .
	$(BIN)/python -c 'from dygenc.environment import install_startup_hook as hook; print(hook())'
	touch $@

$(VENV)/.installed-dev: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -e ".[dev]"
	$(BIN)/python -c 'from dygenc.environment import install_startup_hook as hook; print(hook())'
	touch $@ $(VENV)/.installed

# WordNet for METEOR, from Debian's packages (not on PyPI in a form NLTK reads offline).
$(VENV)/share/wordnet/lexnames: tools/install-wordnet.sh | $(BIN)/python
	bash tools/install-wordnet.sh $(VENV)/share/wordnet

wordnet: $(VENV)/share/wordnet/lexnames

install: $(VENV)/.installed wordnet

install-dev: $(VENV)/.installed-dev wordnet

# `dvc add` also puts the sample into the DVC cache, which queued and --temp experiments read from.
sample: install
	$(BIN)/dygenc sample data
	$(BIN)/dvc add -q data

repro: install
	$(BIN)/dvc repro

demo: sample repro
	@echo
	@echo "Done. Results:"
	@echo "  metrics:     $(BIN)/dvc metrics show"
	@echo "  shards:      artifacts/shards/ (inspect: $(BIN)/dygenc inspect artifacts/shards/val | head)"
	@echo "  experiments: $(BIN)/mlflow ui   (run from this folder; the register stage above printed the runs' address)"

# The formatter and linter check (they never rewrite here: `ruff format` / `ruff check --fix` do).
test: install-dev
	$(BIN)/ruff format --check src tests benchmarks tools
	$(BIN)/ruff check src tests benchmarks tools
	$(BIN)/python -m pytest

ui: install
	$(BIN)/mlflow ui

clean:
	rm -rf artifacts checkpoints
