# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# The CPU build of torch first, so that no CUDA build is pulled in by the dependency
# resolver. Users with CUDA: `make TORCH_SPEC=torch test` (or install torch first).
TORCH_SPEC ?= torch==2.13.0
DEMO_OUT ?= demo_out

.PHONY: test test-fast compiled demo install clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e ".[test]"
	touch $@

install: $(VENV)/.installed

# builds (or loads) the compiled CPU kernels once, before the tests; without a compiler
# it warns and the PyTorch backend serves
compiled: $(VENV)/.installed
	$(PY) -c "from gsplatloc.compiled import cpp_status; print('compiled CPU kernels:', cpp_status()[1])"

test: compiled
	$(VENV)/bin/ruff check gsplatloc tests benchmarks
	$(PY) -m pytest -q

test-fast: compiled
	$(PY) -m pytest -q -m "not slow"

demo: $(VENV)/.installed
	$(VENV)/bin/gsplatloc demo --out $(DEMO_OUT)

clean:
	rm -rf $(VENV) $(DEMO_OUT) build *.egg-info
