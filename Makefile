# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# torch is installed first (tools/install_torch.sh): on Linux without nvidia-smi from
# PyTorch's CPU wheel index (so that no CUDA build is pulled in), falling back to the
# default index where that is unreachable; elsewhere from the default index.
# TORCH_INDEX picks the index (e.g. https://download.pytorch.org/whl/cu128),
# TORCH_SPEC the requirement (e.g. `make TORCH_SPEC=torch test`).
TORCH_SPEC ?= torch==2.13.0
TORCH_INDEX ?=
DEMO_OUT ?= demo_out

.PHONY: test test-fast compiled demo install clean

# the preflight names each missing system part (compiler, OpenMP, Python.h, venv) in one
# line; it stops the install only where no virtual environment can be made
$(VENV)/.installed: pyproject.toml tools/preflight.py tools/install_torch.sh
	$(PYTHON) tools/preflight.py --venv $(VENV)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	TORCH_SPEC="$(TORCH_SPEC)" TORCH_INDEX="$(TORCH_INDEX)" sh tools/install_torch.sh $(PY)
	$(PY) -m pip install -q -e ".[test]"
	touch $@

install: $(VENV)/.installed

# builds (or loads) the compiled CPU kernels once, before the tests: every CPU target this
# machine runs (scalar, avx2, avx512; one line each); without a compiler it warns and the
# PyTorch backend serves
compiled: $(VENV)/.installed
	$(PY) -c "from gsplatloc.compiled import build_all; [print(f'compiled CPU kernels [{t}]:', why) for t, ok, why in build_all()]"

test: compiled
	$(VENV)/bin/ruff check gsplatloc tests benchmarks tools
	$(PY) -m pytest -q

test-fast: compiled
	$(PY) -m pytest -q -m "not slow"

demo: $(VENV)/.installed
	$(VENV)/bin/gsplatloc demo --out $(DEMO_OUT)

clean:
	rm -rf $(VENV) $(DEMO_OUT) build *.egg-info
