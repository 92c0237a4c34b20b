"""A smoke study through the command line: real Ray (two CPUs), real sqlite MLflow in tmp_path."""

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from records import names as N
from study.spec import load_study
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
    # Smoke trials hold two seeds each, and every seed has its own run: 4 tune trials, 2 threshold trials.
    assert len(per_stage["tune"]) == 8 and len(per_stage["threshold"]) == 4
    assert len({t.data.tags[N.TAG_TRIAL_ID] for t in per_stage["threshold"]}) == 2
    assert all(r.info.status == "FINISHED" for r in trials + list(stages.values()))
    # The threshold stage: p in {1, 0.75} x seeds {0, 1}.
    cells = sorted((t.data.tags[N.TAG_P], t.data.tags[N.TAG_SEED]) for t in per_stage["threshold"])
    assert cells == [("0.75", "0"), ("0.75", "1"), ("1", "0"), ("1", "1")]
    names = sorted(t.info.run_name for t in per_stage["threshold"])
    assert names == ["threshold p=0.75 seed=0", "threshold p=0.75 seed=1", "threshold p=1 seed=0",
                     "threshold p=1 seed=1"]
    # Stage runs carry the stage's summary metrics.
    assert stages["threshold"].data.metrics["seed_runs"] == 4 and stages["tune"].data.metrics["trials"] == 4


def test_trial_runs_have_params_tags_and_metric_histories(smoke) -> None:
    cwd, _ = smoke
    client = MlflowClient(f"sqlite:///{cwd / 'mlflow.db'}")
    for run in study_runs(cwd, "cartpole-smoke")[N.ROLE_TRIAL]:
        assert set(config_keys()) <= set(run.data.params)
        assert run.data.params["env_id"] == "CartPole-v1"
        for tag in (N.TAG_ENV, N.TAG_METHOD, N.TAG_P, N.TAG_SEED, N.TAG_STAGE, N.TAG_TRIAL_STATUS):
            assert tag in run.data.tags
        env_steps = [m.step for m in client.get_metric_history(run.info.run_id, "env_steps")]
        assert env_steps == list(range(1400, env_steps[-1] + 1, 1400))  # every update once, in order
        for metric in STABILITY_METRICS:
            history = client.get_metric_history(run.info.run_id, metric)
            assert {m.step for m in history} <= set(env_steps), metric  # step = env_steps
            if metric in ("kl", "entropy", "value_bias", "critic_loss"):
                assert [m.step for m in history] == env_steps, metric  # measured every update
        assert run.data.tags[N.TAG_REPRO_COMMAND].startswith("python -m trainables.ppo CartPole-v1 --preset paper")
        assert N.TAG_REPRO_COMMIT in run.data.tags and run.data.tags[N.TAG_REPRO_PREFIX + "torch"]


def test_optuna_proposes_distinct_configs(smoke) -> None:
    cwd, _ = smoke
    runs = study_runs(cwd, "cartpole-smoke")
    tune = [r for r in runs[N.ROLE_TRIAL] if r.data.tags[N.TAG_STAGE] == "tune"]
    proposals = {(r.data.tags[N.TAG_TRIAL_ID], r.data.params["subsample_fraction"], r.data.params["update_epochs"],
                  r.data.params["d_model"]) for r in tune}
    assert len({p[1:] for p in proposals}) == len(proposals) == 4  # four trials, four distinct configs


def test_summary_says_where_to_look(smoke) -> None:
    cwd, stdout = smoke
    assert "best settings per p (tune stage; score = seed-mean eval_return):" in stdout
    assert f"mlflow ui --backend-store-uri sqlite:///{cwd / 'mlflow.db'} --workers 1" in stdout
    assert "/#/experiments/1/runs?workflowType=machine_learning&searchFilter=" in stdout
    last_tune = [line for line in stdout.splitlines() if line.startswith("[tune] trials 4 done / 0 running")]
    assert last_tune and last_tune[-1].endswith("ETA 0 s")  # all done, even with ASHA's stopped trials
    assert "[threshold] trials 2 done / 0 running / 0 pending; env steps 11.2k of 11.2k (100%)" in stdout
    assert "Configuration for experiment" not in stdout and "A new study created" not in stdout


def test_best_config_and_optuna_study_are_written(smoke, tmp_path: Path) -> None:
    cwd, _ = smoke
    best = json.loads((cwd / "reports" / "cartpole-smoke" / "best_config.json").read_text())
    assert best["per_p"] and all("settings" in v and "score" in v for v in best["per_p"].values())
    snippet = tmp_path / "best_space.py"  # the snippet is a study file that runs the best p = 1 settings
    snippet.write_text(best["search_space_snippet"] + "\n")
    spec = load_study(snippet)
    assert spec.name == "cartpole-smoke-best" and spec.tune is None and spec.threshold is not None
    assert all(spec.base[k] == v for k, v in best["per_p"]["1"]["settings"].items())
    import optuna

    storage = f"sqlite:///{cwd / 'ray_results' / 'cartpole-smoke' / 'optuna.db'}"
    studies = optuna.get_all_study_summaries(storage)
    assert len(studies) == 1 and studies[0].n_trials >= 4
    # The state says which search ran (here Optuna: 4 samples of a larger space) and names its study.
    state = json.loads((cwd / "ray_results" / "cartpole-smoke" / "study_state.json").read_text())
    result = state["stages"]["tune"]["result"]
    assert result["search"] == "optuna TPE (seed 0)" and result["optuna_study"] == studies[0].study_name


def test_seed_runs_carry_their_group_and_the_judged_values(smoke) -> None:
    cwd, stdout = smoke
    trials = study_runs(cwd, "cartpole-smoke")[N.ROLE_TRIAL]
    groups = {(t.data.tags[N.TAG_STAGE], t.data.tags[N.TAG_GROUP]) for t in trials}
    assert groups == {("tune", "1 vanilla"), ("threshold", "1 vanilla"), ("threshold", "0.75 subsample")}
    threshold = [t for t in trials if t.data.tags[N.TAG_STAGE] == "threshold"]
    assert all(t.data.metrics.get(N.JUDGED_FINAL_RETURN) is not None for t in threshold), stdout[-2000:]
    assert "[tune] search: optuna TPE (seed 0)" in stdout


def test_a_seed_runs_repro_command_gives_the_same_metrics(smoke, tmp_path: Path) -> None:
    cwd, _ = smoke
    client = MlflowClient(f"sqlite:///{cwd / 'mlflow.db'}")
    runs = [r for r in study_runs(cwd, "cartpole-smoke")[N.ROLE_TRIAL]
            if r.data.tags[N.TAG_STAGE] == "threshold" and r.data.tags[N.TAG_P] == "0.75"]
    run = max(runs, key=lambda r: int(r.data.tags[N.TAG_SEED]))  # the second seed of its trial
    command = shlex.split(run.data.tags[N.TAG_REPRO_COMMAND])
    assert command[:3] == ["python", "-m", "trainables.ppo"]
    out = tmp_path / "rows.jsonl"
    result = subprocess.run([sys.executable, *command[1:], "--quiet", "--metrics-out", str(out)], cwd=tmp_path,
                            capture_output=True, text=True, timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert result.returncode == 0, result.stderr[-2000:]
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    for metric in {k for row in rows for k in row} - {"sps"}:
        logged = [(int(m.step), m.value) for m in client.get_metric_history(run.info.run_id, metric)]
        rerun = [(int(row["env_steps"]), row[metric]) for row in rows if metric in row]
        assert sorted(logged) == rerun, metric  # the same updates, the same values, bit for bit
