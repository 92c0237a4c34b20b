"""Nothing lost, nothing mixed up, with real processes: a killed driver, a killed trial worker, bad input
refused before Ray, a diverging trial (an edited study refused: tests/test_study_lifecycle.py). Real Ray
(two CPUs), a real sqlite MLflow store in tmp_path. The interrupted studies run a CartPole that holds
still at a gate (tests/gated_env.py), so each kill lands where the test chose, on any machine."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import textwrap
import time
from pathlib import Path

from mlflow.tracking import MlflowClient

from records import names as N
from tests import gated_env
from tests.gated_env import ENV_ID, GATE_VARIABLE, clear_blocked
from tests.study_helpers import new_store, assert_complete_study, run_study, study_command, study_env, study_runs

BUDGET = 21_000  # 15 CartPole updates per seed

STUDY = """
STUDY = {{
    "name": "{name}",
    "env_id": "{env_id}",
    "preset": None,
    "base": {{"eval_interval": 7_000, "eval_episodes": 2}},
    "seeds_per_trial": 2,
    "report_every_steps": 0,
    "threshold": {{"p_grid": {grid}, "seeds": [0, 1], "budget_steps": {budget}}},
}}
"""


def write_study(tmp_path: Path, name: str, grid: str = "[1.0, 0.75]", budget: int = BUDGET) -> Path:
    path = tmp_path / f"{name}_space.py"
    path.write_text(textwrap.dedent(STUDY.format(name=name, env_id=ENV_ID, grid=grid, budget=budget)))
    # Create the store's tables first: two processes migrating one new sqlite file at once collide.
    new_store(tmp_path / "mlflow.db")
    return path


UPDATE = 1400  # env steps per seed per update
TRIALS = 2  # p = 1 and p = 0.75, two seeds each, side by side on the two CPUs


def start(path: Path, cwd: Path, *args: str, gate: Path | None = None) -> subprocess.Popen:
    env = study_env() | ({GATE_VARIABLE: str(gate)} if gate else {})
    return subprocess.Popen(study_command(str(path), *args), cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def shut_gate(tmp_path: Path, updates: int) -> Path:
    """A gate that lets each trial worker take ``updates`` updates of its two seeds (a few steps more
    where an evaluation falls in them) before it waits."""
    return gated_env.shut_gate(tmp_path, updates * 2 * UPDATE)


def wait_blocked(proc: subprocess.Popen, gate: Path) -> list[int]:
    """Wait until both trial workers wait at the gate; returns their pids."""
    return gated_env.wait_blocked(proc, gate, TRIALS)


def kill_driver(proc: subprocess.Popen) -> None:
    """SIGKILL the driver alone (not its Ray processes), as a crash or an OOM kill would."""
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    # The driver's local Ray goes down with it; give its processes a moment to exit.
    time.sleep(3)


def assert_complete(tmp_path: Path, experiment: str, seed_runs: int) -> None:
    assert_complete_study(tmp_path, experiment, trials={"threshold": seed_runs}, budgets={"threshold": BUDGET},
                          metrics=("env_steps", "kl", "critic_loss"))


def test_driver_killed_twice_then_resumed_gives_complete_histories(tmp_path: Path) -> None:
    path = write_study(tmp_path, "killed")
    gate = shut_gate(tmp_path, 3)
    proc = start(path, tmp_path, gate=gate)
    wait_blocked(proc, gate)  # early: each trial 3 of its 15 updates in, the last rows still in MLflow's buffer
    kill_driver(proc)
    clear_blocked(gate)
    proc = start(path, tmp_path, "--resume", gate=gate)
    wait_blocked(proc, gate)  # mid-way: 3 updates past each trial's last checkpoint
    kill_driver(proc)
    gate.unlink()
    result = run_study(str(path), "--resume", cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert_complete(tmp_path, "killed", seed_runs=4)


def worker_pids(session: int, timeout: float = 10.0) -> list[int]:
    # Ray titles a trial worker after the class Tune wraps the trainable in and the task it runs, e.g.
    # ray::ResourceTrainable.train, ray::ResourceTrainable.save; between tasks, ray::ResourceTrainable.
    # Only this study's workers: they share its driver's session (a worker another test's killed driver
    # left behind, still exiting, must not be the one killed here).
    deadline = time.monotonic() + timeout
    while True:
        out = subprocess.run(["pgrep", "-s", str(session), "-f", r"ray::\w*Trainable"], capture_output=True,
                             text=True).stdout
        if out.split() or time.monotonic() > deadline:
            return [int(pid) for pid in out.split()]
        time.sleep(0.1)


def test_a_killed_trial_worker_is_retried_from_its_checkpoint(tmp_path: Path) -> None:
    path = write_study(tmp_path, "worker")
    gate = shut_gate(tmp_path, 3)
    proc = start(path, tmp_path, gate=gate)
    pids = wait_blocked(proc, gate)  # each trial 3 of its 15 updates in
    assert set(pids) <= set(worker_pids(proc.pid)), (pids, worker_pids(proc.pid))  # Ray's trial workers
    for pid in pids:
        os.kill(pid, signal.SIGKILL)
    gate.unlink()  # the retried trials run to the end
    out, err = proc.communicate(timeout=400)
    assert proc.returncode == 0, out[-3000:] + err[-3000:]
    assert "lost its process; retrying from its last checkpoint" in out
    assert_complete(tmp_path, "worker", seed_runs=4)
    # Complete histories would come from a restart too (the rows are deterministic and logged once per
    # env_steps), so where each retry started is read from Tune's own record of the trial, every result it
    # reported: a restore's first result is a checkpoint's step plus one update, past the first update,
    # and repeats every row the checkpoint held; a restart would begin again at 1400 env steps, one row.
    files = sorted(tmp_path.glob("ray_results/worker/threshold-*/*/result.json"))
    assert len(files) == 2  # the two trials of two seeds
    for file in files:  # both workers were killed inside a step, so both trials were retried
        results = [json.loads(line) for line in file.read_text().splitlines()]
        retries = [i for i, r in enumerate(results) if i > 0 and r["iterations_since_restore"] == 1]
        assert len(retries) == 1, (file, retries)
        killed, first = results[retries[0] - 1], results[retries[0]]
        # Past the first update (a restart begins at 1400), and from a checkpoint of at most the 3 updates
        # the gate let through (it stopped each worker inside its 4th).
        assert UPDATE < first["env_steps"] <= 4 * UPDATE, (file, killed["env_steps"], first["env_steps"])
        steps = list(range(UPDATE, int(first["env_steps"]) + 1, UPDATE))
        assert {seed: [row["env_steps"] for row in rows] for seed, rows in first["history"].items()} == \
            {"0": steps, "1": steps}
        assert [r["env_steps"] for r in results[retries[0]:]] == list(range(int(first["env_steps"]), BUDGET + 1, UPDATE))


def closed_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_fast_clear_failures_before_ray(tmp_path: Path) -> None:
    """Each bad input fails in seconds with its own message, and no Ray session is started: Ray is pointed
    at an empty folder of its own (RAY_TMPDIR), where a started Ray would create ray/session_*, and no
    process may name that folder."""
    import shutil
    import tempfile

    path = write_study(tmp_path, "checks", budget=2800)
    typo = tmp_path / "typo_space.py"
    typo.write_text(path.read_text().replace(f'"{ENV_ID}"', '"CartPoel-v1"'))
    port, db = closed_port(), f"mlflow-{os.getpid()}.db"
    cases = [
        ((str(path), "--tracking-uri", f"http://127.0.0.1:{port}"),
         f"error: cannot connect to the MLflow server http://127.0.0.1:{port}: connection refused"),
        ((str(path), "--tracking-uri", f"sqlite:////proc/{db}"),
         f"error: the folder /proc for the MLflow database {db} is not writable"),
        ((str(path), "--storage-path", "/proc/ray_results"),
         "error: cannot create the folder /proc/ray_results for Tune's storage (--storage-path)"),
        ((str(typo),), "error: env_id 'CartPoel-v1' is not a registered gymnasium environment; closest registered: CartPole-v1"),
        ((str(tmp_path),), "is a directory"),
        ((str(path), "--num-cpus", "-1"), "argument --num-cpus: expected an integer >= 1, got -1"),
    ]
    ray_tmp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))  # short: Ray's socket paths are limited
    env = {**study_env(), "RAY_TMPDIR": str(ray_tmp)}
    try:
        for args, message in cases:
            started = time.monotonic()
            result = run_study(*args, cwd=tmp_path, timeout=120, env=env)
            assert result.returncode == 2, (args, result.stdout[-1000:], result.stderr[-1000:])
            assert message in result.stderr and "Traceback" not in result.stderr, (args, result.stderr[-1000:])
            assert time.monotonic() - started < 60, args  # seconds, not the 4 minutes of MLflow's retries
            assert not list(ray_tmp.iterdir()), (args, list(ray_tmp.rglob("*"))[:5])  # no Ray session
            ray = subprocess.run(["pgrep", "-f", str(ray_tmp)], capture_output=True, text=True).stdout
            assert not ray.split(), (args, ray)  # and no process of one left running
            assert not (tmp_path / "ray_results" / "checks").exists() or args[0] == str(path)
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert "checks" not in {e.name for e in MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}").search_experiments()}


def test_a_diverging_trial_is_recorded_and_the_others_are_not_touched(tmp_path: Path) -> None:
    path = tmp_path / "diverge_space.py"
    path.write_text(textwrap.dedent("""
        STUDY = {
            "name": "diverge", "env_id": "CartPole-v1", "seeds_per_trial": 1,
            "base": {"eval_interval": 1400, "eval_episodes": 1},
            "tune": {"space": {"subsample_fraction": {"choice": [1.0]}, "critic_lr": {"choice": [5e-4, 1e6]}},
                     "num_samples": 2, "budget_steps": 8400, "scheduler": {"type": "none"}},
        }
    """))
    result = run_study(str(path), cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]  # divergence is a result
    assert "diverged" in result.stdout
    runs = study_runs(tmp_path, "diverge")
    by_lr = {r.data.params["critic_lr"]: r for r in runs[N.ROLE_TRIAL]}
    bad, good = by_lr["1000000.0"], by_lr["0.0005"]
    assert bad.info.status == "FAILED" and bad.data.tags[N.TAG_TRIAL_STATUS] == N.STATUS_DIVERGED
    assert bad.data.tags[N.TAG_DIVERGED_METRIC] and int(bad.data.tags[N.TAG_DIVERGED_UPDATE]) >= 1
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    bad_steps = [m.step for m in client.get_metric_history(bad.info.run_id, "env_steps")]
    assert bad_steps == list(range(1400, 1400 * int(bad.data.tags[N.TAG_DIVERGED_UPDATE]) + 1, 1400))
    assert good.data.tags[N.TAG_TRIAL_STATUS] == N.STATUS_COMPLETED
    assert [m.step for m in client.get_metric_history(good.info.run_id, "env_steps")] == list(range(1400, 8401, 1400))
    stage = runs[N.ROLE_STAGE][0]
    assert stage.info.status == "FINISHED" and stage.data.metrics["diverged_seeds"] == 1
    best = json.loads((tmp_path / "reports" / "diverge" / "best_config.json").read_text())
    assert best["per_p"]["1"]["settings"] == {"critic_lr": 0.0005}  # the diverged config scores worst
