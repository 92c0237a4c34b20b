# Set-up and checks. `make demo` and `make test` create .venv on first use.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test install clean

# Every recipe may write .pyc files (see the install's comment).
unexport PYTHONDONTWRITEBYTECODE

$(STAMP): pyproject.toml constraints.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; set PYTHON=/path/to/python3.11"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first and exactly: this version resolves to the CPU build here; a looser request may pull CUDA.
	# --no-compile: pip would byte-compile all 20,700 modules it installs (75 CPU-s here, one core); Python
	# compiles a module the first time it is imported instead. Where the environment sets
	# PYTHONDONTWRITEBYTECODE=1 (this machine does) no .pyc would ever be written and every process would
	# compile torch, Ray, MLflow and scipy again (13.2 s instead of 6.1 s to import them), so the recipes here
	# run without it (unexport above), and the install imports the stack once: 4,000 modules, 10 CPU-s.
	$(PY) -m pip install --quiet --no-compile torch==2.13.0
	$(PY) -m pip install --quiet --no-compile -c constraints.txt -e '.[test]'
	$(PY) -c "import torch, ray.tune, mlflow, optuna, scipy.stats, matplotlib.pyplot, gymnasium, mujoco, pyarrow.parquet"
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
