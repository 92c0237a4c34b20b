"""The same command against a real Ray cluster (``ray start --head`` on loopback) with --address, logging
to an MLflow store named by --tracking-uri."""

import shutil
import tempfile
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from study import names as N
from tests.study_helpers import ROOT, run_study, study_env, study_runs

RAY = str(Path(sys.executable).with_name("ray"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def cluster(tmp_path: Path):
    port = free_port()
    env = study_env()
    temp_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # Ray's socket paths must stay under 107 bytes
    start = subprocess.run([RAY, "start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1",
                            "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats",
                            f"--temp-dir={temp_dir}"], capture_output=True, text=True, env=env,
                           timeout=180)
    assert start.returncode == 0, start.stdout + start.stderr
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([RAY, "stop", "--force"], capture_output=True, env=env, timeout=120)
        shutil.rmtree(temp_dir, ignore_errors=True)


def test_study_runs_on_an_existing_cluster(cluster: str, tmp_path: Path) -> None:
    work = tmp_path / "work"
    work.mkdir()
    store = tmp_path / "tracking"  # --tracking-uri: MLflow somewhere other than the working directory
    store.mkdir()
    result = run_study(str(ROOT / "search_spaces" / "cartpole.py"), "--smoke", "--stage", "threshold",
                       "--address", cluster, "--tracking-uri", f"sqlite:///{store / 'mlflow.db'}", cwd=work)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert not (work / "mlflow.db").exists()
    runs = study_runs(store, "cartpole-smoke")
    assert len(runs[N.ROLE_TRIAL]) == 4 and len(runs[N.ROLE_STAGE]) == 1
    assert all(r.info.status == "FINISHED" for r in runs[N.ROLE_TRIAL])
