"""--resume without the Tune storage continues from MLflow's record alone: after a kill, with ray_results
wiped, and on a fresh store that an archive was imported into. Seed runs MLflow holds complete are not run
again, the others are; an edited study is still refused. Real Ray (two CPUs), Optuna, MLflow sqlite."""

from __future__ import annotations

import json
import shutil
import subprocess
import textwrap
from pathlib import Path

from mlflow.tracking import MlflowClient

from records import archive as A
from records import names as N
from tests.study_helpers import kill_at_event, run_study, study_command, study_env, study_runs

BUDGET = 4200  # 3 CartPole updates per seed

STUDY = """
STUDY = {{
    "name": "recov",
    "env_id": "CartPole-v1",
    "seeds_per_trial": 1,
    "base": {{"eval_interval": 1400, "eval_episodes": 1}},
    "tune": {{"space": {{"subsample_fraction": {{"choice": [1.0, 0.75]}}, "update_epochs": {{"choice": [1, 2]}}}},
             "num_samples": 2, "budget_steps": 2800, "scheduler": {{"type": "none"}}}},
    "threshold": {{"p_grid": [1.0, 0.75], "seeds": [0, 1], "budget_steps": {budget}}},
}}
"""


def histories(uri: str) -> dict[str, tuple[str, list[tuple[int, float]]]]:
    """Per seed run (by name): its id and eval_return history."""
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("recov")
    out = {}
    for run in client.search_runs([exp.experiment_id], max_results=1000):
        if run.data.tags.get(N.TAG_ROLE) == N.ROLE_TRIAL:
            out[run.info.run_name] = (run.info.run_id, run.info.status, run.data.tags.get(N.TAG_TRIAL_STATUS),
                                      [(m.step, m.value) for m in client.get_metric_history(run.info.run_id, "eval_return")])
    return out


def assert_complete(folder: Path) -> None:
    runs = study_runs(folder, "recov")
    assert sorted(r.data.tags[N.TAG_STAGE] for r in runs[N.ROLE_STAGE]) == ["threshold", "tune"]
    assert all(r.info.status == "FINISHED" for r in runs[N.ROLE_STAGE])
    trials = runs[N.ROLE_TRIAL]
    assert sorted(r.data.tags[N.TAG_STAGE] for r in trials) == ["threshold"] * 4 + ["tune"] * 2
    client = MlflowClient(f"sqlite:///{folder / 'mlflow.db'}")
    for run in trials:
        budget = BUDGET if run.data.tags[N.TAG_STAGE] == "threshold" else 2800
        steps = [m.step for m in client.get_metric_history(run.info.run_id, "env_steps")]
        assert steps == list(range(1400, budget + 1, 1400)), (run.info.run_name, steps)
        assert run.info.status == "FINISHED" and run.data.tags[N.TAG_TRIAL_STATUS] == N.STATUS_COMPLETED
    assert len({(r.data.tags[N.TAG_P], r.data.tags[N.TAG_SEED]) for r in trials
                if r.data.tags[N.TAG_STAGE] == "threshold"}) == 4


def test_resume_from_mlflow_alone_and_from_an_imported_archive(tmp_path: Path) -> None:
    first = tmp_path / "first"
    first.mkdir()
    path = tmp_path / "recov_space.py"
    path.write_text(textwrap.dedent(STUDY.format(budget=BUDGET)))
    uri = f"sqlite:///{first / 'mlflow.db'}"
    MlflowClient(uri).search_experiments()  # the store's tables first
    proc = subprocess.Popen(study_command(str(path)), cwd=first, env=study_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    assert kill_at_event(proc, first, "recov", "threshold-trial-end"), "no threshold trial ended"
    before = histories(uri)
    done = {name: h for name, h in before.items() if h[2] == N.STATUS_COMPLETED}
    assert any(name.startswith("threshold") for name in done)
    assert A.main(["export", "--experiment", "recov", "--out", str(tmp_path / "archive"), "--tracking-uri", uri]) == 0

    # The storage is gone; an edited study is refused against the plan MLflow recorded, before Ray starts.
    shutil.rmtree(first / "ray_results")
    edited = tmp_path / "edited_space.py"
    edited.write_text(textwrap.dedent(STUDY.format(budget=2 * BUDGET)))
    refused = run_study(str(edited), "--resume", cwd=first, timeout=120)
    assert refused.returncode == 2, refused.stdout[-2000:] + refused.stderr[-2000:]
    assert "error: the threshold stage of study 'recov' started with another plan" in refused.stderr
    assert f"budget_steps: {BUDGET} -> {2 * BUDGET}" in refused.stderr and "Traceback" not in refused.stderr
    shutil.rmtree(first / "ray_results")

    result = run_study(str(path), "--resume", cwd=first)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "recovered from MLflow" in result.stdout and "[tune] finished before" in result.stdout
    assert_complete(first)
    after = histories(uri)
    for name, (run_id, _, status, history) in done.items():  # complete seed runs were not run again: same
        # run, same history; one the kill caught between its trial_status tag and its end is now ended.
        assert after[name] == (run_id, "FINISHED", status, history), name

    # A fresh folder and store: import the archive taken after the kill, then --resume to the end.
    second = tmp_path / "second"
    second.mkdir()
    assert A.main(["import", str(tmp_path / "archive"), "--tracking-uri", f"sqlite:///{second / 'mlflow.db'}"]) == 0
    again = run_study(str(path), "--resume", cwd=second)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert_complete(second)
    summary = json.loads((second / "reports" / "recov" / "summary.json").read_text())
    assert summary == json.loads((first / "reports" / "recov" / "summary.json").read_text())


TUNE_ONLY = """
STUDY = {
    "name": "recov-tune",
    "env_id": "CartPole-v1",
    "seeds_per_trial": 1,
    "base": {"eval_interval": 1400, "eval_episodes": 1},
    "tune": {"space": {"subsample_fraction": {"choice": [1.0, 0.75]}, "update_epochs": {"choice": [1, 2]}},
             "num_samples": 3, "budget_steps": 4200, "scheduler": {"type": "none"}},
}
"""


def test_an_unfinished_tune_stage_continues_from_mlflow_alone(tmp_path: Path) -> None:
    """Killed as its first trial ends, storage wiped: the complete trials count (told to a rebuilt Optuna
    study), only the remaining ones run, and no configuration runs twice."""
    import optuna

    path = tmp_path / "recov_tune_space.py"
    path.write_text(textwrap.dedent(TUNE_ONLY))
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    MlflowClient(uri).search_experiments()
    proc = subprocess.Popen(study_command(str(path)), cwd=tmp_path, env=study_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    assert kill_at_event(proc, tmp_path, "recov-tune", "tune-seed-run-end"), "no tune trial ended"
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("recov-tune")
    done = {r.info.run_id: [(m.step, m.value) for m in client.get_metric_history(r.info.run_id, "env_steps")]
            for r in client.search_runs([exp.experiment_id])
            if r.data.tags.get(N.TAG_TRIAL_STATUS) == N.STATUS_COMPLETED}
    assert done
    shutil.rmtree(tmp_path / "ray_results")

    result = run_study(str(path), "--resume", cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert f"[tune] recovered from MLflow: {len(done)} complete trial(s) count" in result.stdout
    trials = study_runs(tmp_path, "recov-tune")[N.ROLE_TRIAL]
    assert len(trials) == 3 and all(r.data.tags[N.TAG_TRIAL_STATUS] == N.STATUS_COMPLETED for r in trials)
    assert len({(r.data.params["subsample_fraction"], r.data.params["update_epochs"]) for r in trials}) == 3
    for run_id, steps in done.items():  # not run again
        assert [(m.step, m.value) for m in client.get_metric_history(run_id, "env_steps")] == steps
    storage = f"sqlite:///{tmp_path / 'ray_results' / 'recov-tune' / 'optuna.db'}"
    (name,) = optuna.get_all_study_names(storage)
    complete = [t for t in optuna.load_study(study_name=name, storage=storage).trials
                if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(complete) >= 3  # the recovered trials told first, then the new ones
    best = json.loads((tmp_path / "reports" / "recov-tune" / "best_config.json").read_text())
    assert best["per_p"]
