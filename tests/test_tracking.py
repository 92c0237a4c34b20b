"""The MLflow callback on a real sqlite store: background writes, nothing lost or doubled across a pickle."""

import pickle
import sqlite3
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient
from ray.tune.experiment import Trial

from study import names as N
from study.tracking import MlflowTrialLogger, get_or_create_experiment, new_stage_run
from trainables.tune_trainable import HISTORY


def rows(start: int, count: int) -> list[dict[str, float]]:
    """Per-update metric rows at env steps start, start + 1400, ..."""
    return [{"env_steps": float(start + 1400 * i), "kl": 0.01 * i, "entropy": 0.69, "sps": 1e4}
            for i in range(count)]


@pytest.fixture()
def logger(tmp_path: Path) -> tuple[MlflowTrialLogger, MlflowClient]:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    experiment_id = get_or_create_experiment(client, "tracking-test")
    parent = new_stage_run(client, experiment_id, N.STAGE_THRESHOLD, str(tmp_path / "tune"), {})
    # flush_seconds=0: every result is handed to the writer thread at once.
    return MlflowTrialLogger(uri, experiment_id, parent, N.STAGE_THRESHOLD, flush_seconds=0.0), client


def test_pickled_logger_keeps_unwritten_batches_and_writes_each_point_once(logger, tmp_path: Path) -> None:
    log, client = logger
    trial = Trial("PPO", config={"env_id": "CartPole-v1", "seed": 3}, trial_id="t1", stub=True)
    log.on_trial_start(0, [trial], trial)
    # Another connection holds the database's write lock, so the writer thread waits with every batch
    # pending (and Tune's round trips do not: on_trial_result returns at once).
    blocker = sqlite3.connect(tmp_path / "mlflow.db")
    blocker.execute("BEGIN EXCLUSIVE")
    for first in range(1400, 28_001, 2800):  # ten reports of two updates each
        log.on_trial_result(0, [trial], trial, {HISTORY: rows(first, 2), "env_steps": first + 1400})
    # Tune pickles callbacks with its experiment state while batches may still be in flight.
    restored = pickle.loads(pickle.dumps(log))
    blocker.rollback()
    blocker.close()
    assert sum(len(m) for m in restored._buffer.values()) == 20 * 4  # env_steps, kl, entropy, sps x 20
    log.flush(wait=True)
    restored.flush(wait=True)  # writes the batches that were pending at pickling time again
    run_id = restored._runs["t1"]
    steps = [m.step for m in client.get_metric_history(run_id, "kl")]
    assert steps == list(range(1400, 28_001, 1400))  # every point once, in order
    assert client.get_run(run_id).data.params["seed"] == "3"
    restored.on_trial_complete(0, [trial], trial)
    assert client.get_run(run_id).info.status == "FINISHED"


def test_a_failed_write_is_raised_in_the_driver(logger) -> None:
    log, client = logger
    trial = Trial("PPO", config={"env_id": "CartPole-v1"}, trial_id="t2", stub=True)
    log.on_trial_start(0, [trial], trial)
    client.delete_run(log._runs["t2"])  # MLflow refuses metrics for a deleted run
    log.on_trial_result(0, [trial], trial, {HISTORY: rows(1400, 1), "env_steps": 1400})
    with pytest.raises(RuntimeError, match="writing metrics to MLflow at sqlite:.* failed: MlflowException"):
        log.flush(wait=True)
