"""Helpers shared by the study integration tests: run the real command line, read the real MLflow store."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mlflow.tracking import MlflowClient

from records import names as N

ROOT = Path(__file__).resolve().parents[1]


def study_env() -> dict[str, str]:
    """The environment of a study subprocess: local Ray unless told otherwise, no auth warning."""
    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "PYTHONPATH": str(ROOT)}
    env.pop("RAY_ADDRESS", None)
    return env


def study_command(*args: str) -> list[str]:
    """``python -m study.run ARGS``."""
    return [sys.executable, "-m", "study.run", *args]


def run_study(*args: str, cwd: Path, timeout: int = 600,
              env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``python -m study.run ARGS`` in ``cwd`` (its MLflow db and Tune storage land there), with
    ``env`` (default: ``study_env()``), run to its end: a process forked by this test worker's fork server
    (tests/study_forkserver.py), which has the libraries imported already; STUDY_TEST_FORKSERVER=0 runs a
    new interpreter instead."""
    env = study_env() if env is None else env
    if os.environ.get("STUDY_TEST_FORKSERVER", "1") == "0":
        return subprocess.run(study_command(*args), capture_output=True, text=True, cwd=cwd, timeout=timeout,
                              env=env)
    return _ForkServer.get().run(list(args), cwd=Path(cwd), env=env, timeout=timeout)


class _ForkServer:
    """The client side of tests/study_forkserver.py: one server per test process, started on first use."""

    _instance: _ForkServer | None = None

    def __init__(self) -> None:
        self.proc = subprocess.Popen([sys.executable, str(ROOT / "tests" / "study_forkserver.py")],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=study_env(),
                                     cwd=ROOT)
        self.pending = b""

    @classmethod
    def get(cls) -> _ForkServer:
        if cls._instance is None or cls._instance.proc.poll() is not None:
            cls._instance = cls()
        return cls._instance

    def _reply(self, key: str, timeout: float | None) -> int:
        """The next reply line's ``key``, read from the pipe's descriptor itself (a buffered reader could
        hold the next line where select() cannot see it)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        fd = self.proc.stdout.fileno()
        while b"\n" not in self.pending:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not select.select([fd], [], [], left)[0]:
                raise TimeoutError
            chunk = os.read(fd, 4096)
            if not chunk:
                raise RuntimeError(f"the study fork server ended (exit status {self.proc.wait()})")
            self.pending += chunk
        line, self.pending = self.pending.split(b"\n", 1)
        return int(json.loads(line)[key])

    def run(self, argv: list[str], cwd: Path, env: dict[str, str], timeout: float) -> subprocess.CompletedProcess:
        command = study_command(*argv)
        with tempfile.TemporaryDirectory(prefix="study-run-") as folder:
            out, err = Path(folder, "stdout"), Path(folder, "stderr")
            request = {"argv": argv, "cwd": str(cwd.resolve()), "env": dict(env), "stdout": str(out),
                       "stderr": str(err)}
            self.proc.stdin.write(json.dumps(request) + "\n")
            self.proc.stdin.flush()
            pid = self._reply("pid", 180)  # the first request waits for the server's imports
            try:
                rc = self._reply("rc", timeout)
            except TimeoutError:
                os.kill(pid, signal.SIGKILL)
                self._reply("rc", 60)
                raise subprocess.TimeoutExpired(command, timeout, out.read_text(errors="replace"),
                                                err.read_text(errors="replace")) from None
            return subprocess.CompletedProcess(command, rc, out.read_text(errors="replace"),
                                               err.read_text(errors="replace"))


def new_store(path: Path) -> str:
    """A new, empty MLflow sqlite store at ``path`` (records.store.new_sqlite_store: a copy of the cached
    empty schema instead of MLflow's seconds of migrations); its URI."""
    from records.store import new_sqlite_store

    new_sqlite_store(path)
    return f"sqlite:///{path}"


def study_runs(cwd: Path, experiment: str) -> dict[str, list]:
    """The experiment's runs by role (stage, trial, analysis)."""
    client = MlflowClient(f"sqlite:///{cwd / 'mlflow.db'}")
    exp = client.get_experiment_by_name(experiment)
    assert exp is not None, f"no MLflow experiment '{experiment}'"
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    by_role: dict[str, list] = {}
    for run in runs:
        by_role.setdefault(run.data.tags.get(N.TAG_ROLE, ""), []).append(run)
    return by_role


def study_context(spec, tmp_path: Path, resume: bool):
    """What run_study builds for a stage (``study.stages.Context``): the state from the storage's file and
    the experiment, with the store, storage and report folder in ``tmp_path``."""
    from study import stages
    from study.state import StudyState
    from study.tracking import get_or_create_experiment

    storage, uri = str(tmp_path / "ray_results"), f"sqlite:///{tmp_path / 'mlflow.db'}"
    experiment_id = get_or_create_experiment(MlflowClient(uri), spec.name)
    return stages.Context(spec, storage, uri, experiment_id, StudyState.load(storage, spec.name), resume,
                          report_dir=tmp_path / "reports")


# -- events a kill can be triggered by (read-only sqlite queries; also used by benchmarks/kill_sweep.py) --

def _count(db: Path, query: str) -> int:
    import sqlite3

    if not db.exists():
        return 0
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1.0) as connection:
            return int(connection.execute(query).fetchone()[0])
    except sqlite3.Error:  # not created yet, or locked for a moment by a writer
        return 0


def optuna_finished(cwd: Path, study: str) -> int:
    """Tune trials the tune stage's persisted Optuna study holds as finished (told); a repeated proposal
    that the searcher answers at once is no trial's end and is not counted (a version of the study that
    names no Tune trial ids in Optuna: every finished Optuna trial)."""
    db = cwd / "ray_results" / study / "optuna.db"
    finished = "t.state in ('COMPLETE', 'PRUNED')"
    if _count(db, "select count(*) from trial_user_attributes where key = 'tune_trial_id'"):
        return _count(db, "select count(*) from trials t join trial_user_attributes a on a.trial_id = t.trial_id "
                          f"where a.key = 'tune_trial_id' and {finished}")
    return _count(db, f"select count(*) from trials t where {finished}")


def mlflow_ended(cwd: Path, stage: str) -> int:
    """Seed runs of the stage that MLflow shows as ended (tag trial_status set)."""
    return _count(cwd / "mlflow.db",
                  "select count(*) from tags s join tags t on s.run_uuid = t.run_uuid "
                  f"where s.key = 'stage' and s.value = '{stage}' and t.key = 'trial_status'")


EVENTS = {
    "tune-trial-end": lambda cwd, study: optuna_finished(cwd, study),
    "tune-seed-run-end": lambda cwd, study: mlflow_ended(cwd, "tune"),
    "threshold-trial-end": lambda cwd, study: mlflow_ended(cwd, "threshold"),
}
"""Kill points by event: the first time the count goes above what it was when watching began."""


def kill_at_event(proc, cwd: Path, study: str, event: str, timeout: float = 300.0, poll: float = 0.05) -> bool:
    """SIGKILL the process group of ``proc`` (started with ``start_new_session``) as soon as ``event``
    happens; False when the process ended (or the timeout passed) first."""
    count = EVENTS[event]
    before = count(cwd, study)
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        if count(cwd, study) > before:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            time.sleep(2)  # the killed Ray's processes exit
            return True
        time.sleep(poll)
    return False


def assert_complete_study(folder: Path, experiment: str, trials: dict[str, int], budgets: dict[str, int],
                          metrics: tuple[str, ...] = ("env_steps",), interval: int = 1400) -> None:
    """A study that ended whole, however often it was killed and resumed: one FINISHED stage run per stage
    in ``trials`` (continued, never duplicated), ``trials[stage]`` seed runs of each stage, every one
    FINISHED and completed with each of ``metrics`` logged once per update from ``interval`` to its stage's
    budget (none missing, none twice), and no threshold (p, method, seed) cell run twice."""
    runs = study_runs(folder, experiment)
    stages = runs.get(N.ROLE_STAGE, [])
    assert sorted(r.data.tags[N.TAG_STAGE] for r in stages) == sorted(trials), [r.info.run_name for r in stages]
    assert all(r.info.status == "FINISHED" for r in stages), [(r.info.run_name, r.info.status) for r in stages]
    seed_runs = runs.get(N.ROLE_TRIAL, [])
    counts = {stage: sum(r.data.tags[N.TAG_STAGE] == stage for r in seed_runs) for stage in trials}
    assert counts == trials, [r.info.run_name for r in seed_runs]
    client = MlflowClient(f"sqlite:///{folder / 'mlflow.db'}")
    for run in seed_runs:
        expected = list(range(interval, budgets[run.data.tags[N.TAG_STAGE]] + 1, interval))
        for metric in metrics:
            steps = [m.step for m in client.get_metric_history(run.info.run_id, metric)]
            assert steps == expected, (run.info.run_name, metric, steps)
        assert run.info.status == "FINISHED" and run.data.tags[N.TAG_TRIAL_STATUS] == N.STATUS_COMPLETED, \
            (run.info.run_name, run.info.status, run.data.tags.get(N.TAG_TRIAL_STATUS))
    cells = [(r.data.tags[N.TAG_P], r.data.tags.get(N.TAG_METHOD), r.data.tags[N.TAG_SEED]) for r in seed_runs
             if r.data.tags[N.TAG_STAGE] == "threshold"]
    assert len(set(cells)) == len(cells), sorted(cells)
