# Set-up on a fresh machine needs only Python 3.11 and pip: every target creates .venv first.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv test test-all lint demo bench clean

# --no-compile: pip would byte-compile every installed module (24 of its 44 s here); Python compiles the ones
# a run imports, once, on first import
$(STAMP): pyproject.toml
	@command -v $(PY) >/dev/null 2>&1 || { echo "python3.11 not found; set PY=/path/to/python3.11"; exit 1; }
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q --no-compile -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

# PYTHONDONTWRITEBYTECODE cleared: the suite's many CLI subprocesses then import jaxdrive's compiled bytecode
test: $(STAMP)
	$(BIN)/ruff check jaxdrive kernels experiments tests
	PYTHONDONTWRITEBYTECODE= $(BIN)/python -m pytest -n auto --dist loadfile

test-all: $(STAMP)
	$(BIN)/python -m pip install -q torch==2.13.0 -e '.[test,sb3,rl,highway,bench,peers,export]'
	$(BIN)/ruff check jaxdrive kernels experiments tests
	PYTHONDONTWRITEBYTECODE= JAXDRIVE_FUZZ_EXAMPLES=10000 $(BIN)/python -m pytest -n auto --dist loadfile -m ''

lint: $(STAMP)
	$(BIN)/ruff check jaxdrive kernels experiments tests

demo: $(STAMP)
	$(BIN)/jaxdrive demo --out out

bench: $(STAMP)
	for f in experiments/bench/*.py; do $(BIN)/python $$f --json || exit 1; done

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache
