"""Helpers shared by the study integration tests: run the real command line, read the real MLflow store."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from mlflow.tracking import MlflowClient

from study import names as N

ROOT = Path(__file__).resolve().parents[1]


def study_env() -> dict[str, str]:
    """The environment of a study subprocess: local Ray unless told otherwise, no auth warning."""
    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "PYTHONPATH": str(ROOT)}
    env.pop("RAY_ADDRESS", None)
    return env


def study_command(*args: str) -> list[str]:
    """``python -m study.run ARGS``."""
    return [sys.executable, "-m", "study.run", *args]


def run_study(*args: str, cwd: Path, timeout: int = 600,
              env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``python -m study.run ARGS`` in ``cwd`` (its MLflow db and Tune storage land there), with
    ``env`` (default: ``study_env()``)."""
    return subprocess.run(study_command(*args), capture_output=True, text=True, cwd=cwd, timeout=timeout,
                          env=study_env() if env is None else env)


def study_runs(cwd: Path, experiment: str) -> dict[str, list]:
    """The experiment's runs by role (stage, trial, analysis)."""
    client = MlflowClient(f"sqlite:///{cwd / 'mlflow.db'}")
    exp = client.get_experiment_by_name(experiment)
    assert exp is not None, f"no MLflow experiment '{experiment}'"
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    by_role: dict[str, list] = {}
    for run in runs:
        by_role.setdefault(run.data.tags.get(N.TAG_ROLE, ""), []).append(run)
    return by_role
