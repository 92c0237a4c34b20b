"""The study command line at its edges, with real processes: Ctrl-C while Ray starts, a "~" storage path,
a resumed tune stage that changes the threshold stage's plan. Real Ray (two CPUs), real sqlite MLflow."""

from __future__ import annotations

import os
import signal
import subprocess
import textwrap
import time
from pathlib import Path

from mlflow.tracking import MlflowClient

from records import names as N
from study import stages as S
from study.spec import load_study
from study.state import FAILED, StageState, StudyState, fingerprint
from study.tracking import end_stage_run, get_or_create_experiment, new_stage_run
from tests.study_helpers import new_store, run_study, study_command, study_env, study_runs

THRESHOLD_ONLY = """
STUDY = {
    "name": "tilde", "env_id": "CartPole-v1", "seeds_per_trial": 1,
    "base": {"eval_interval": 1400, "eval_episodes": 1},
    "threshold": {"p_grid": [1.0], "seeds": [0], "budget_steps": 1400},
}
"""


def ray_started(pid: int) -> bool:
    """True once the driver ``pid`` has started Ray's GCS server (its child process): Ray is starting."""
    return subprocess.run(["pgrep", "-P", str(pid), "gcs_server"], capture_output=True).returncode == 0


def test_ctrl_c_while_ray_starts_is_an_interruption_and_a_tilde_storage_is_the_home_folder(tmp_path: Path) -> None:
    path = tmp_path / "tilde_space.py"
    path.write_text(textwrap.dedent(THRESHOLD_ONLY))
    new_store(tmp_path / "mlflow.db")  # the tables, created once
    home = tmp_path / "home"
    home.mkdir()
    env = {**study_env(), "HOME": str(home)}
    args = (str(path), "--storage-path", "~/rr")
    proc = subprocess.Popen(study_command(*args), cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not ray_started(proc.pid) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # whatever of its Ray is left (its own session)
        except ProcessLookupError:
            pass
    assert proc.returncode == 130, out[-2000:] + err[-2000:]
    assert "interrupted (Ctrl-C); continue with: python -m study.run" in err and "Traceback" not in err, err[-2000:]

    result = run_study(*args, "--resume", cwd=tmp_path, env=env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert (home / "rr" / "tilde" / "study_state.json").is_file()  # where the lock and the preflight looked
    assert not (tmp_path / "~").exists()
    assert f"Tune results, checkpoints and the study state: {home / 'rr'}/tilde" in result.stdout


CHANGED = """
STUDY = {
    "name": "changed", "env_id": "CartPole-v1", "seeds_per_trial": 1,
    "base": {"eval_interval": 1400, "eval_episodes": 1},
    "tune": {"space": {"critic_lr": {"choice": [5e-4]}}, "num_samples": 1, "budget_steps": 1400,
             "scheduler": {"type": "none"}},
    "threshold": {"p_grid": [1.0, 0.75], "seeds": [0], "budget_steps": 1400},
}
"""


def test_a_resumed_tune_stage_that_changes_the_threshold_plan_stops_with_one_error(tmp_path: Path) -> None:
    path = tmp_path / "changed_space.py"
    path.write_text(textwrap.dedent(CHANGED))
    spec = load_study(path)
    uri, storage = f"sqlite:///{tmp_path / 'mlflow.db'}", str(tmp_path / "ray_results")
    client = MlflowClient(uri)
    experiment_id = get_or_create_experiment(client, "changed")
    # An earlier session: the tune stage failed (a trial failed for good) after choosing critic_lr 1e-3
    # for p = 1, and the threshold stage started with that choice, then failed too.
    before = {"1": {"critic_lr": 1e-3}}
    state = StudyState("changed")
    for stage, plan, result in ((N.STAGE_TUNE, S.tune_plan(spec), {"best_per_p": before}),
                                (N.STAGE_THRESHOLD, S.threshold_plan(spec, before), {})):
        run_id = new_stage_run(client, experiment_id, stage, {})
        end_stage_run(client, run_id, "FAILED", error="a trial failed for good")
        state.stages[stage] = StageState(FAILED, fingerprint(plan), plan, run_id, result=result)
    state.save(storage)

    # --resume reruns the tune stage, which now chooses critic_lr 5e-4 (its only configuration).
    result = run_study(str(path), "--resume", cwd=tmp_path)
    assert result.returncode == 2, result.stdout[-3000:] + result.stderr[-3000:]
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert errors == ["error: the threshold stage of study 'changed' started with another plan (fingerprint "
                      f"{state.stages[N.STAGE_THRESHOLD].fingerprint}, now "
                      f"{fingerprint(S.threshold_plan(spec, {'1': {'critic_lr': 5e-4}}))}); what changed:"]
    assert "critic_lr: 0.001 -> 0.0005" in result.stderr and "Traceback" not in result.stderr
    runs = study_runs(tmp_path, "changed")
    stages = {r.data.tags[N.TAG_STAGE]: r for r in runs[N.ROLE_STAGE]}
    assert stages[N.STAGE_TUNE].info.status == "FINISHED"
    assert stages[N.STAGE_THRESHOLD].info.status == "FAILED"  # left as it was: not reopened, not re-marked
    assert {r.data.tags[N.TAG_STAGE] for r in runs[N.ROLE_TRIAL]} == {N.STAGE_TUNE}  # no threshold trial ran
