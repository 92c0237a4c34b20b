"""The MLflow callback on a real sqlite store: per-seed runs, background writes, each update written once."""

import math
import pickle
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient
from ray.tune.experiment import Trial

from records import names as N
from study.callbacks import MlflowTrialLogger
from records.store import resolve_tracking_uri
from study.tracking import get_or_create_experiment, new_stage_run
from trainables.trial_config import DIVERGENCE, HISTORY


def rows(start: int, count: int) -> list[dict[str, float]]:
    """Per-update rows at env steps start, start + 1400, ... (eval_return only on every other one)."""
    return [{"env_steps": float(start + 1400 * i), "kl": 0.01 * i, "entropy": 0.69, "sps": 1e4,
             **({"eval_return": 10.0 * i} if i % 2 == 0 else {})} for i in range(count)]


@pytest.fixture()
def logger(tmp_path: Path) -> tuple[MlflowTrialLogger, MlflowClient]:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    experiment_id = get_or_create_experiment(client, "tracking-test")
    parent = new_stage_run(client, experiment_id, N.STAGE_THRESHOLD, {})
    # flush_seconds=0: every result is handed to the writer thread at once.
    return MlflowTrialLogger(uri, experiment_id, parent, N.STAGE_THRESHOLD, ("subsample_fraction",),
                             flush_seconds=0.0), client


CONFIG = {"env_id": "CartPole-v1", "subsample_fraction": 0.75, "seeds": [3, 4]}


def test_one_run_per_seed_named_for_what_it_is(logger) -> None:
    log, client = logger
    trial = Trial("PPO", config=CONFIG, trial_id="t0", stub=True)
    log.on_trial_start(0, [trial], trial)
    log.on_trial_result(0, [trial], trial, {HISTORY: {"3": rows(1400, 3), "4": rows(1400, 3)}})
    log.flush(wait=True)
    runs = {seed: client.get_run(log._runs[("t0", seed)]) for seed in (3, 4)}
    assert runs[3].info.run_name == "threshold p=0.75 seed=3"
    assert runs[4].data.tags[N.TAG_P] == runs[4].data.params["subsample_fraction"] == "0.75"
    # Absent means not measured: eval_return has only the updates that evaluated.
    assert [m.step for m in client.get_metric_history(runs[3].info.run_id, "eval_return")] == [1400, 4200]
    assert [m.step for m in client.get_metric_history(runs[3].info.run_id, "kl")] == [1400, 2800, 4200]


def test_rows_lost_with_the_driver_are_filled_from_the_replay_and_none_written_twice(logger) -> None:
    log, client = logger
    log.flush_seconds = 1e9  # rows stay in the driver's buffer until flushed
    trial = Trial("PPO", config=CONFIG, trial_id="t1", stub=True)
    log.on_trial_start(0, [trial], trial)
    log.on_trial_result(0, [trial], trial, {HISTORY: {"3": rows(1400, 2), "4": rows(1400, 2)}})
    log.flush(wait=True)  # the first two updates reach MLflow
    for first in range(4200, 14_001, 2800):  # four more reports that never leave the buffer
        log.on_trial_result(0, [trial], trial, {HISTORY: {"3": rows(first, 2), "4": rows(first, 2)}})
    # The driver dies here. A new session restores the pickled logger (Tune pickles callbacks with its
    # experiment state), and the restored trial repeats every row of its checkpoint (8 updates), then
    # trains on.
    restored = pickle.loads(pickle.dumps(log))
    restored.on_trial_result(0, [trial], trial, {HISTORY: {"3": rows(1400, 10), "4": rows(1400, 10)}})
    restored.flush(wait=True)
    again = pickle.loads(pickle.dumps(restored))  # and once more: nothing is written twice
    again.on_trial_result(0, [trial], trial, {HISTORY: {"3": rows(1400, 10)}})
    again.flush(wait=True)
    for seed in (3, 4):
        run_id = again._run_for(trial, seed)  # found again by its tags
        assert [m.step for m in client.get_metric_history(run_id, "kl")] == list(range(1400, 14_001, 1400))
    again.on_trial_complete(0, [trial], trial)
    assert client.get_run(again._runs[("t1", 3)]).info.status == "FINISHED"


def test_non_finite_values_are_logged_and_a_diverged_seed_is_marked(logger) -> None:
    log, client = logger
    trial = Trial("PPO", config=CONFIG, trial_id="t3", stub=True)
    log.on_trial_start(0, [trial], trial)
    bad = {"env_steps": 2800.0, "kl": float("nan"), "critic_loss": float("inf"), "entropy": 0.6, "sps": 1.0}
    log.on_trial_result(0, [trial], trial, {HISTORY: {"3": rows(1400, 1) + [bad], "4": rows(1400, 2)},
                                            DIVERGENCE: {"3": {"update": 2, "env_steps": 2800, "metric": "kl",
                                                               "value": float("nan")}}})
    log.flush(wait=True)
    run = client.get_run(log._runs[("t3", 3)])
    assert run.info.status == "FAILED" and run.data.tags[N.TAG_TRIAL_STATUS] == N.STATUS_DIVERGED
    assert (run.data.tags[N.TAG_DIVERGED_METRIC], run.data.tags[N.TAG_DIVERGED_UPDATE]) == ("kl", "2")
    kl = client.get_metric_history(run.info.run_id, "kl")
    assert [m.step for m in kl] == [1400, 2800] and math.isnan(kl[-1].value)
    log.on_trial_complete(0, [trial], trial)
    other = client.get_run(log._runs[("t3", 4)])
    assert other.info.status == "FINISHED" and client.get_run(run.info.run_id).info.status == "FAILED"


def test_a_failed_write_is_raised_in_the_driver(logger) -> None:
    log, client = logger
    trial = Trial("PPO", config={"env_id": "CartPole-v1"}, trial_id="t2", stub=True)
    log.on_trial_start(0, [trial], trial)
    client.delete_run(log._runs[("t2", 0)])  # MLflow refuses metrics for a deleted run
    log.on_trial_result(0, [trial], trial, {HISTORY: {"0": rows(1400, 1)}})
    with pytest.raises(RuntimeError, match="writing metrics to MLflow at sqlite:.* failed: MlflowException"):
        log.flush(wait=True)


def test_one_tracking_uri_rule(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert resolve_tracking_uri(None) == f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:///other.db")
    assert resolve_tracking_uri(None) == f"sqlite:///{tmp_path / 'other.db'}"
    assert resolve_tracking_uri("http://mlflow:5000") == "http://mlflow:5000"
