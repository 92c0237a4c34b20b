# Set-up and checks. `make demo` and `make test` create .venv on first use.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test install clean

$(STAMP): pyproject.toml constraints.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; set PYTHON=/path/to/python3.11"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first and exactly: this version resolves to the CPU build here; a looser request may pull CUDA.
	# pip byte-compiles what it installs (about a minute of CPU here). Without it, where the environment sets
	# PYTHONDONTWRITEBYTECODE=1 (this machine does), no .pyc is ever written and every process compiles
	# torch, Ray, MLflow and scipy from source again: 13.2 s instead of 6.1 s to import them, and the
	# suite's CPU time twice as much (a clean clone's make test: 22.7 min against 12.8 min).
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -c constraints.txt -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m study.run search_spaces/demo/cartpole_quick.py

# Two workers, one test file each at a time (a file's module fixtures run once; tests/conftest.py hands out
# the longest files first): most tests wait on Ray starts, subprocesses and sqlite, so two share the 2-core
# CI machine well. Three were tried on a clean clone: 21.3 min and 24 CPU-min instead of 12.7 and 14.2
# (three local Rays at once starve each other, and their daemons burn CPU while they wait).
TEST_WORKERS ?= 2

test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=10

clean:
	rm -rf $(VENV) runs ray_results mlruns mlflow.db .pytest_cache
