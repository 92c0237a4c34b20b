"""An interrupted study continues with --resume: no trial or metric point lost, none duplicated. The study
runs a CartPole that holds still at a gate (tests/gated_env.py), so Ctrl-C lands mid-way on any machine."""

import signal
import subprocess
import textwrap
import time
from pathlib import Path

from mlflow.tracking import MlflowClient

from records import names as N
from tests.gated_env import ENV_ID, GATE_VARIABLE, shut_gate, wait_blocked
from tests.study_helpers import new_store, assert_complete_study, run_study, study_command, study_env, study_runs

BUDGET = 28_000  # 20 CartPole rollouts per trial: long enough to interrupt after the first few

STUDY = f"""
STUDY = {{
    "name": "resume",
    "env_id": "{ENV_ID}",
    "preset": None,
    "base": {{"eval_interval": 14_000}},
    "threshold": {{"p_grid": [1.0, 0.75], "seeds": [0], "budget_steps": {BUDGET}}},
}}
"""


def logged_steps(db: Path) -> int:
    """Env steps logged so far over all trial runs (0 while nothing is there)."""
    if not db.exists():
        return 0
    client = MlflowClient(f"sqlite:///{db}")
    exp = client.get_experiment_by_name("resume")
    if exp is None:
        return 0
    return sum(int(r.data.metrics.get("env_steps", 0)) for r in client.search_runs([exp.experiment_id])
               if r.data.tags.get(N.TAG_ROLE) == N.ROLE_TRIAL)


def test_interrupt_then_resume(tmp_path: Path) -> None:
    path = tmp_path / "resume_space.py"
    path.write_text(textwrap.dedent(STUDY))
    # Create the store's tables first: two processes migrating one new sqlite file at once collide.
    new_store(tmp_path / "mlflow.db")
    gate = shut_gate(tmp_path, 4 * 1400)  # each trial (one seed) 4 of its 20 updates in
    proc = subprocess.Popen(study_command(str(path)), cwd=tmp_path, env=study_env() | {GATE_VARIABLE: str(gate)},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_blocked(proc, gate, 2)
    proc.send_signal(signal.SIGINT)
    time.sleep(1)
    gate.unlink()  # the workers may finish the step they were in; the study stops all the same
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, out[-2000:] + err[-2000:]
    assert "--resume" in err
    interrupted_at = logged_steps(tmp_path / "mlflow.db")
    assert 0 < interrupted_at < 2 * BUDGET

    result = run_study(str(path), "--resume", cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    # The interrupted stage run continued, not duplicated; no metric point lost or logged twice.
    assert_complete_study(tmp_path, "resume", trials={"threshold": 2}, budgets={"threshold": BUDGET})

    # Resuming a finished study runs nothing again.
    again = run_study(str(path), "--resume", cwd=tmp_path)
    assert again.returncode == 0 and "[threshold] finished before" in again.stdout
    assert len(study_runs(tmp_path, "resume")[N.ROLE_TRIAL]) == 2
