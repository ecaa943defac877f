# tpgen: `make demo` sets up and runs the main job, `make test` the whole test suite (with the
# doctests of the package), `make docs` the documentation site (warnings are errors).
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python

.PHONY: demo test bench docs install clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,target,lmi,hil,flash,control,plot,dask,docs]'
	touch $@

install: $(VENV)/.installed

# the preset's design reproduces the paper (and warns: its uniform grid misses omega = 0,
# so emit refuses it); the module is the same servo on the refined grid
demo: install
	$(VENV)/bin/tpgen design
	$(VENV)/bin/tpgen emit examples/dc_servo.toml --target dsp --force
	$(VENV)/bin/tpgen sil build/dc_servo --duration 30

test: install
	$(PY) -m pytest -q -n auto --dist loadgroup --durations=10 tests --doctest-modules tpgen

# the figures the pages quote are measured first (docs/figures.py -> docs/_generated/)
docs: install
	$(PY) docs/figures.py
	$(VENV)/bin/sphinx-build -W --keep-going -q -b html docs build/docs

bench: install
	$(PY) benchmarks/run.py

clean:
	rm -rf build .pytest_cache docs/_generated docs/api/_autosummary
