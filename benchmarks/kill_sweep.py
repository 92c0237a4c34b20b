"""Kill the study driver at several moments, resume, and count what MLflow holds (run by hand, not CI).

    python benchmarks/kill_sweep.py            # the demo study: kills at 3 8 15 25 40 55 s and at three events
    python benchmarks/kill_sweep.py --kill-at 10 30 --kill-on tune-trial-end --study search_spaces/demo/cartpole_quick.py
    python benchmarks/kill_sweep.py --repo /path/to/another/checkout   # the same sweep on another version

For every kill point, in a fresh temporary folder: ``python -m study.run STUDY`` is started, SIGKILLed
(the driver alone, as a crash or the OOM killer would) after that many seconds, or, for an event point,
its whole process group as soon as the event shows (polled every 50 ms): ``tune-trial-end`` (the tune
stage's Optuna study holds its first finished trial), ``tune-seed-run-end`` (MLflow shows the first
ended tune seed run: the issue's reproduction), ``threshold-trial-end`` (the first ended threshold seed
run); then it is ``--resume``d to the end. The table says, per kill point: the exit code of the resume, the stage, trial and analysis
runs in MLflow, and over the trial runs: updates logged, holes (updates missing between a run's first
and last step, or before its budget although the run says completed), duplicated steps, and runs
left RUNNING.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mlflow.tracking import MlflowClient

HERE = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(HERE))
from tests.study_helpers import EVENTS, kill_at_event  # noqa: E402


def count(db: Path) -> dict[str, int]:
    """What the store holds: runs per role, updates, holes, duplicates, runs left RUNNING."""
    client = MlflowClient(f"sqlite:///{db}")
    out = {"stage runs": 0, "trial runs": 0, "analysis runs": 0, "updates": 0, "holes": 0, "duplicates": 0,
           "left RUNNING": 0}
    for experiment in client.search_experiments():
        for run in client.search_runs([experiment.experiment_id], max_results=5000):
            role = run.data.tags.get("role", "")
            key = f"{role} runs"
            if key in out:
                out[key] += 1
            if run.info.status == "RUNNING":
                out["left RUNNING"] += 1
            if role != "trial":
                continue
            steps = [int(m.step) for m in client.get_metric_history(run.info.run_id, "env_steps")]
            if not steps:
                continue
            rollout = int(run.data.params.get("rollout_steps", min(steps)))
            budget = int(run.data.params.get("total_steps", max(steps)))
            completed = run.data.tags.get("trial_status") == "completed"
            end = budget if completed else max(steps)
            expected = set(range(rollout, end + 1, rollout))
            out["updates"] += len(set(steps))
            out["holes"] += len(expected - set(steps))
            out["duplicates"] += len(steps) - len(set(steps))
    return out


def sweep_point(repo: Path, study: Path, point: float | str, timeout: float) -> dict[str, int | str]:
    """One kill point: seconds after the start (a number) or an event name (``EVENTS``)."""
    import runpy

    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "PYTHONPATH": str(repo)}
    env.pop("RAY_ADDRESS", None)
    python = str(repo / ".venv" / "bin" / "python") if (repo / ".venv").exists() else sys.executable
    name = runpy.run_path(str(study))["STUDY"]["name"]
    with tempfile.TemporaryDirectory(prefix="kill-sweep-") as folder:
        cwd = Path(folder)
        command = [python, "-m", "study.run", str(study)]
        proc = subprocess.Popen(command, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        started = time.monotonic()
        if isinstance(point, str):
            killed = kill_at_event(proc, cwd, name, point, timeout=timeout)
            label = f"{point} ({time.monotonic() - started:.0f} s)" if killed else f"{point} (never happened)"
        else:
            time.sleep(point)
            killed = proc.poll() is None
            if killed:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                time.sleep(3)  # the driver's local Ray goes down with it
            label = f"{point:g} s" + ("" if killed else " (ended before)")
        if proc.poll() is None:
            proc.wait()
        resume = subprocess.Popen(command + ["--resume"], cwd=cwd, env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, start_new_session=True)
        try:
            out, err = resume.communicate(timeout=timeout)
            code: int | str = resume.returncode
        except subprocess.TimeoutExpired:
            os.killpg(resume.pid, signal.SIGKILL)  # its Ray too
            out, err = resume.communicate()
            code = f"timeout ({timeout:g} s)"
        row: dict[str, int | str] = {"kill at": label, "resume exit": code}
        if code != 0:
            row["resume error"] = (err.strip().splitlines() or [""])[-1][:80]
            log = Path(tempfile.gettempdir()) / f"kill-sweep-{label.split()[0]}.log"
            log.write_text(out + "\n----- stderr -----\n" + err)
            row["log"] = str(log)
        try:
            row.update(count(cwd / "mlflow.db"))
        except Exception as exc:  # noqa: BLE001 - a broken store is a result of the sweep, not a crash of it
            row["store"] = f"unreadable: {type(exc).__name__}: {str(exc).splitlines()[0][:80]}"
        return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repo", type=Path, default=HERE, help="checkout whose study.run is swept")
    parser.add_argument("--study", type=Path, default=None,
                        help="study file (default: the checkout's search_spaces/demo/cartpole_quick.py)")
    parser.add_argument("--kill-at", type=float, nargs="*", default=[3, 8, 15, 25, 40, 55], metavar="S",
                        help="timed kill points, seconds after the start")
    parser.add_argument("--kill-on", nargs="*", default=list(EVENTS), choices=list(EVENTS), metavar="EVENT",
                        help=f"event-triggered kill points: {', '.join(EVENTS)}")
    parser.add_argument("--timeout", type=float, default=900, help="seconds a resume may take")
    args = parser.parse_args(argv)
    repo = args.repo.resolve()
    study = (args.study or repo / "search_spaces" / "demo" / "cartpole_quick.py").resolve()
    rows = []
    for point in [*args.kill_at, *args.kill_on]:
        rows.append(sweep_point(repo, study, point, args.timeout))
        print(rows[-1], flush=True)  # as it comes: a sweep takes long
    keys = list(dict.fromkeys(k for row in rows for k in row))
    for row in rows:
        for key in keys:
            row.setdefault(key, "")
    widths = [max(len(k), *(len(str(r[k])) for r in rows)) for k in keys]
    print(f"kill sweep of {study} ({repo})")
    print("  ".join(k.ljust(w) for k, w in zip(keys, widths)))
    for row in rows:
        print("  ".join(str(row[k]).ljust(w) for k, w in zip(keys, widths)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
