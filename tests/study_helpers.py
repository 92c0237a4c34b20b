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


def study_context(spec, tmp_path: Path, resume: bool):
    """What run_study builds for a stage (``study.stages.Context``): the state from the storage's file and
    the experiment, with the store, storage and report folder in ``tmp_path``."""
    from study import stages
    from study.state import StudyState
    from study.tracking import get_or_create_experiment

    storage, uri = str(tmp_path / "ray_results"), f"sqlite:///{tmp_path / 'mlflow.db'}"
    experiment_id = get_or_create_experiment(MlflowClient(uri), spec.name)
    return stages.Context(spec, storage, uri, experiment_id, StudyState.load(storage, spec.name), resume,
                          report_dir=tmp_path / "reports")
