"""A driver killed at the moment a trial ends (triggered by the event, not a time) resumes to a complete
study: the tune stage's persisted Optuna study and Tune's saved state are reconciled (a trial Optuna
holds as finished is neither told again nor run again), and a threshold trial's end is survived too.
Real Ray (two CPUs), Optuna and a sqlite MLflow store in tmp_path."""

from __future__ import annotations

import subprocess
import textwrap
from pathlib import Path

import optuna
from mlflow.tracking import MlflowClient

from records import names as N
from study.search import TUNE_TRIAL_ID
from tests.study_helpers import kill_at_event, run_study, study_command, study_env, study_runs

BUDGET = 4200  # 3 CartPole updates per seed

STUDY = f"""
STUDY = {{
    "name": "killev",
    "env_id": "CartPole-v1",
    "seeds_per_trial": 1,
    "base": {{"eval_interval": 1400, "eval_episodes": 1}},
    "tune": {{"space": {{"subsample_fraction": {{"choice": [1.0, 0.75]}}, "update_epochs": {{"choice": [1, 2]}}}},
             "num_samples": 3, "budget_steps": {BUDGET}, "scheduler": {{"type": "none"}}}},
    "threshold": {{"p_grid": [1.0, 0.75], "seeds": [0], "budget_steps": {BUDGET}}},
}}
"""


def start(path: Path, cwd: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(study_command(str(path), *args), cwd=cwd, env=study_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)


def checkpoints(folder: Path) -> dict[str, list[tuple[str, float]]]:
    """Every tune trial's checkpoints (name, modification time): a trial run again saves new ones."""
    out: dict[str, list[tuple[str, float]]] = {}
    for path in sorted(folder.glob("tune-*/*/checkpoint_*")):
        out.setdefault(path.parent.name, []).append((path.name, path.stat().st_mtime))
    return out


def test_kill_at_trial_ends_then_resume_to_a_complete_study(tmp_path: Path) -> None:
    path = tmp_path / "killev_space.py"
    path.write_text(textwrap.dedent(STUDY))
    MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}").search_experiments()  # the store's tables first
    folder = tmp_path / "ray_results" / "killev"

    proc = start(path, tmp_path)
    assert kill_at_event(proc, tmp_path, "killev", "tune-trial-end"), "the study ended before a tune trial did"
    storage = f"sqlite:///{folder / 'optuna.db'}"
    (name,) = optuna.get_all_study_names(storage)
    told = {t.user_attrs[TUNE_TRIAL_ID]: t.value for t in optuna.load_study(study_name=name, storage=storage).trials
            if t.state.is_finished() and TUNE_TRIAL_ID in t.user_attrs}
    assert told
    saved_at_kill = checkpoints(folder)

    proc = start(path, tmp_path, "--resume")
    assert kill_at_event(proc, tmp_path, "killev", "threshold-trial-end"), "no threshold trial ended"

    result = run_study(str(path), "--resume", cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "UpdateFinishedTrialError" not in result.stdout + result.stderr

    study = optuna.load_study(study_name=name, storage=storage)
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE and TUNE_TRIAL_ID in t.user_attrs]
    assert len(complete) == 3 and not [t for t in study.trials if t.state == optuna.trial.TrialState.RUNNING]
    assert len({t.user_attrs[TUNE_TRIAL_ID] for t in complete}) == 3
    for trial_id, value in told.items():  # neither told again (same value) nor run again (no new checkpoint)
        assert {t.user_attrs[TUNE_TRIAL_ID]: t.value for t in complete}[trial_id] == value
        assert checkpoints(folder)[trial_id] == saved_at_kill[trial_id], trial_id

    runs = study_runs(tmp_path, "killev")
    assert sorted(r.data.tags[N.TAG_STAGE] for r in runs[N.ROLE_STAGE]) == ["threshold", "tune"]
    assert all(r.info.status == "FINISHED" for r in runs[N.ROLE_STAGE])
    trials = runs[N.ROLE_TRIAL]
    assert sorted(r.data.tags[N.TAG_STAGE] for r in trials) == ["threshold"] * 2 + ["tune"] * 3
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    for run in trials:
        steps = [m.step for m in client.get_metric_history(run.info.run_id, "env_steps")]
        assert steps == [1400, 2800, 4200], (run.info.run_name, steps)
        assert run.info.status == "FINISHED" and run.data.tags[N.TAG_TRIAL_STATUS] == N.STATUS_COMPLETED
    assert (tmp_path / "reports" / "killev" / "summary.json").exists()
