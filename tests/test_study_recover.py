"""--resume without the Tune storage continues an unfinished tune stage from MLflow's record alone. (A whole
study resumed from MLflow alone, after an archive taken mid-study is imported into a fresh store, is
tests/test_study_lifecycle.py.) Real Ray (two CPUs), Optuna, MLflow sqlite."""

from __future__ import annotations

import json
import shutil
import subprocess
import textwrap
from pathlib import Path

from mlflow.tracking import MlflowClient

from records import names as N
from tests.study_helpers import (new_store, kill_at_event, run_study, study_command, study_env,
                                 study_runs)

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
    uri = new_store(tmp_path / "mlflow.db")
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
