# tpgen: `make demo` sets up and runs the main job, `make test` the whole test suite.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python

.PHONY: demo test bench install clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,target,lmi,hil,flash,control,plot,dask]'
	touch $@

install: $(VENV)/.installed

# the preset's design reproduces the paper (and warns: its uniform grid misses omega = 0,
# so emit refuses it); the module is the same servo on the refined grid
demo: install
	$(VENV)/bin/tpgen design
	$(VENV)/bin/tpgen emit examples/dc_servo.toml --target dsp --force
	$(VENV)/bin/tpgen sil build/dc_servo --duration 30

test: install
	$(PY) -m pytest -q -n auto --dist loadgroup

bench: install
	$(PY) benchmarks/run.py

clean:
	rm -rf build .pytest_cache
