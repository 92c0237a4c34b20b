"""A smoke study through the command line: real Ray (two CPUs), real sqlite MLflow in tmp_path."""

from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from study import names as N
from tests.study_helpers import ROOT, run_study, study_runs
from trainables.ppo.config import config_keys
from trainables.ppo.metrics import STABILITY_METRICS


@pytest.fixture(scope="module")
def smoke(tmp_path_factory) -> tuple[Path, str]:
    cwd = tmp_path_factory.mktemp("smoke")
    result = run_study(str(ROOT / "search_spaces" / "cartpole.py"), "--smoke", cwd=cwd)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return cwd, result.stdout


def test_stage_runs_and_nested_trial_runs(smoke) -> None:
    cwd, _ = smoke
    runs = study_runs(cwd, "cartpole-smoke")
    stages = {r.data.tags[N.TAG_STAGE]: r for r in runs[N.ROLE_STAGE]}
    assert set(stages) == {"tune", "threshold"}
    trials = runs[N.ROLE_TRIAL]
    per_stage = {s: [t for t in trials if t.data.tags[N.TAG_PARENT] == stages[s].info.run_id] for s in stages}
    assert len(per_stage["tune"]) == 4 and len(per_stage["threshold"]) == 4
    assert all(r.info.status == "FINISHED" for r in trials + list(stages.values()))
    # The threshold stage: p in {1, 0.75} x seeds {0, 1}.
    cells = sorted((t.data.tags[N.TAG_P], t.data.tags[N.TAG_SEED]) for t in per_stage["threshold"])
    assert cells == [("0.75", "0"), ("0.75", "1"), ("1", "0"), ("1", "1")]


def test_trial_runs_have_params_tags_and_metric_histories(smoke) -> None:
    cwd, _ = smoke
    client = MlflowClient(f"sqlite:///{cwd / 'mlflow.db'}")
    for run in study_runs(cwd, "cartpole-smoke")[N.ROLE_TRIAL]:
        assert set(config_keys()) <= set(run.data.params)
        assert run.data.params["env_id"] == "CartPole-v1"
        for tag in (N.TAG_ENV, N.TAG_METHOD, N.TAG_P, N.TAG_SEED, N.TAG_STAGE, N.TAG_TRIAL_STATUS):
            assert tag in run.data.tags
        env_steps = [m.step for m in client.get_metric_history(run.info.run_id, "env_steps")]
        assert env_steps == sorted(env_steps) and env_steps[0] == 1400 and len(set(env_steps)) == len(env_steps)
        for metric in STABILITY_METRICS:
            history = client.get_metric_history(run.info.run_id, metric)
            assert [m.step for m in history] == env_steps, metric  # one point per update, step = env_steps


def test_optuna_proposes_distinct_configs(smoke) -> None:
    cwd, _ = smoke
    runs = study_runs(cwd, "cartpole-smoke")
    tune = [r for r in runs[N.ROLE_TRIAL] if r.data.tags[N.TAG_STAGE] == "tune"]
    proposals = {(r.data.params["subsample_fraction"], r.data.params["update_epochs"], r.data.params["d_model"])
                 for r in tune}
    assert len(proposals) == len(tune) == 4


def test_summary_says_where_to_look(smoke) -> None:
    cwd, stdout = smoke
    assert "best settings per p (tune stage):" in stdout
    assert f"mlflow ui --backend-store-uri sqlite:///{cwd / 'mlflow.db'}" in stdout
    assert "[threshold] 4/4" in stdout and "[tune] 4/4" in stdout
