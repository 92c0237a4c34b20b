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
	# --no-compile: pip would byte-compile all ~21k installed modules (about a minute of CPU on the 2-core
	# machine); Python compiles the few thousand a study imports on their first import instead, once.
	$(PY) -m pip install --quiet --no-compile torch==2.13.0
	$(PY) -m pip install --quiet --no-compile -c constraints.txt -e '.[test]'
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
