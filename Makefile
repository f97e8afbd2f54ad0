# Every target does its own set-up on a fresh machine: a .venv with torch first, then hspose.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# The torch requirement of the first install step; e.g. TORCH_SPEC='torch==2.13.0+cu128' for one build.
TORCH_SPEC ?= torch==2.13.0
# Where that step looks for torch (empty: pip's configured index; on Linux, PyPI serves the CUDA build):
#   TORCH_INDEX=https://download.pytorch.org/whl/cpu     the CPU build      (passed as --index-url)
#   TORCH_INDEX=https://download.pytorch.org/whl/cu128   a CUDA 12.8 build  (passed as --index-url)
#   TORCH_EXTRA_INDEX=URL                                 searched as well as pip's index (--extra-index-url)
TORCH_INDEX ?=
TORCH_EXTRA_INDEX ?=
TORCH_INDEX_ARGS := $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX)) $(if $(TORCH_EXTRA_INDEX),--extra-index-url $(TORCH_EXTRA_INDEX))
# libgomp's spin-waiting makes 2-thread forwards up to 10x slower on shared cores.
export OMP_WAIT_POLICY ?= PASSIVE
DEMO_DIR ?= runs/demo

.PHONY: setup test test-fast lint demo bench clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH_INDEX_ARGS) "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

setup: $(VENV)/.installed

lint: setup
	$(VENV)/bin/ruff check src tests benchmarks

test: setup lint
	$(PY) -m pytest -q -p no:cacheprovider

# Everything but the tests marked slow (training runs, subprocesses, ONNX tracing, full-width
# official networks); `make test` runs those too.
test-fast: setup lint
	$(PY) -m pytest -q -p no:cacheprovider -m "not slow"

demo: setup
	$(VENV)/bin/hspose demo --out $(DEMO_DIR)

bench: setup
	$(PY) benchmarks/bench_inference.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
