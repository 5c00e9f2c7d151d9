# Every target creates (once) and uses the virtual environment at .venv.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: setup test train bench docs data clean

setup: $(VENV)/.installed

# uv fetches in parallel, less than half pip's time (docs/performance.md); pip where uv cannot be had.
# Byte-compiled at install: PYTHONDONTWRITEBYTECODE is set on the CI machines, so files imported
# uncompiled would be compiled again by every process.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	( $(PY) -m pip install -q uv && $(PY) -m uv pip install -q --python $(PY) --compile-bytecode -e ".[test]" ) || \
	  ( $(PY) -m pip install -q --upgrade pip && $(PY) -m pip install -q -e ".[test]" )
	touch $@

# Two workers: the suite is mostly single-threaded compiles and subprocesses. worksteal: a worker that runs
# dry takes tests queued for the other, so both end together (the long tests go first: tests/conftest.py).
test: setup
	$(PY) -m pytest -n 2 --dist worksteal

# A short real training run (a few minutes on 2 CPU cores) that ends with the evaluation table.
train: setup
	$(PY) -m zson_jax.train split=14_8 preset=quick out_dir=runs/quick resume=true

bench: setup
	$(PY) -m zson_jax.bench

docs: setup
	$(PY) experiments/scenes_doc.py

# Regenerate the packaged data from ../shared/data (only where the raw data is at hand).
data: setup
	$(PY) -m zson_jax.data.package

clean:
	rm -rf $(VENV) runs .pytest_cache
