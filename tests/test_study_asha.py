"""ASHA stops weak trials: a tune stage where half the proposals cannot learn (actor_lr 1e-7).

Built so that ASHA must stop one: the space (2 x 2 choices) is no larger than num_samples, so it is
enumerated in a fixed order, and one CPU runs the trials one after another; every weak trial scores the same 9.4 (same seed, same init), so the
cutoff is the 75th percentile (reduction factor 4), which is above 9.4 as soon as one learning trial
(~300 after one update) has reached the rung before a weak one.
"""

import textwrap
from pathlib import Path

from mlflow.tracking import MlflowClient

from records import names as N
from tests.study_helpers import run_study, study_runs

BUDGET = 8400  # six CartPole rollouts

STUDY = f"""
STUDY = {{
    "name": "asha",
    "env_id": "CartPole-v1",
    "base": {{"eval_interval": 1400}},
    "seeds_per_trial": 1,
    "tune": {{
        "space": {{"subsample_fraction": {{"choice": [1.0]}}, "actor_lr": {{"choice": [3e-3, 1e-7]}},
                  "update_epochs": {{"choice": [4, 8]}}}},
        "num_samples": 8,
        "budget_steps": {BUDGET},
        "scheduler": {{"type": "asha", "grace_steps": 1400, "reduction_factor": 4}},
        "search": {{"type": "optuna", "seed": 0}},
    }},
}}
"""


def test_asha_stops_at_least_one_trial(tmp_path: Path) -> None:
    path = tmp_path / "asha_space.py"
    path.write_text(textwrap.dedent(STUDY))
    result = run_study(str(path), "--num-cpus", "1", cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    trials = study_runs(tmp_path, "asha")[N.ROLE_TRIAL]
    assert len(trials) == 4  # the four configurations, each once
    last_step = {r.info.run_id: max(m.step for m in client.get_metric_history(r.info.run_id, "env_steps"))
                 for r in trials}
    stopped = [r for r in trials if r.data.tags[N.TAG_TRIAL_STATUS] == N.STATUS_STOPPED]
    completed = [r for r in trials if r.data.tags[N.TAG_TRIAL_STATUS] == N.STATUS_COMPLETED]
    assert stopped, "ASHA stopped no trial"
    assert all(last_step[r.info.run_id] < BUDGET for r in stopped)
    assert completed and all(last_step[r.info.run_id] == BUDGET for r in completed)
    assert f"ASHA stopped {len(stopped)} of 4 trials" in result.stdout
