"""Kill the study driver at several moments, resume, and count what MLflow holds (run by hand, not CI).

    python benchmarks/kill_sweep.py                                    # the demo study, kills at 3 8 15 25 40 55 s
    python benchmarks/kill_sweep.py --kill-at 10 30 --study search_spaces/demo/cartpole_quick.py
    python benchmarks/kill_sweep.py --repo /path/to/another/checkout   # the same sweep on another version

For every kill point, in a fresh temporary folder: ``python -m study.run STUDY`` is started, SIGKILLed
(the driver alone, as a crash or the OOM killer would) after that many seconds, then ``--resume``d to
the end. The table says, per kill point: the exit code of the resume, the stage, trial and analysis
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


def sweep_point(repo: Path, study: Path, seconds: float, timeout: float) -> dict[str, int | str]:
    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "PYTHONPATH": str(repo)}
    env.pop("RAY_ADDRESS", None)
    python = str(repo / ".venv" / "bin" / "python") if (repo / ".venv").exists() else sys.executable
    with tempfile.TemporaryDirectory(prefix="kill-sweep-") as folder:
        cwd = Path(folder)
        command = [python, "-m", "study.run", str(study)]
        proc = subprocess.Popen(command, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        time.sleep(seconds)
        finished_before = proc.poll() is not None
        if not finished_before:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            time.sleep(3)  # the driver's local Ray goes down with it
        resumed = subprocess.run(command + ["--resume"], cwd=cwd, env=env, capture_output=True, text=True,
                                 timeout=timeout)
        row: dict[str, int | str] = {"kill at": f"{seconds:g} s" + (" (ended before)" if finished_before else ""),
                                     "resume exit": resumed.returncode}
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
    parser.add_argument("--kill-at", type=float, nargs="+", default=[3, 8, 15, 25, 40, 55], metavar="S")
    parser.add_argument("--timeout", type=float, default=900, help="seconds a resume may take")
    args = parser.parse_args(argv)
    repo = args.repo.resolve()
    study = (args.study or repo / "search_spaces" / "demo" / "cartpole_quick.py").resolve()
    rows = [sweep_point(repo, study, s, args.timeout) for s in args.kill_at]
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
