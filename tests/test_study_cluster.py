"""Ray start-up and token authentication against real clusters (``ray start --head`` on loopback).

Two clusters per module, started at once: one with token authentication on, its token made the way
Ray documents (``ray get-auth-token --generate`` writes ``~/.ray/auth_token`` of the head's HOME, then
``RAY_AUTH_MODE=token ray start --head``), and one with authentication off. ``study.ray_setup.init_ray``
runs in driver subprocesses with a clean environment (no ``RAY_*`` variables but the ones a case sets)
and its own HOME, so that nobody's ``~/.ray/auth_token`` is read or written. The study command runs on
the token cluster end to end.

Each cluster is stopped by signalling its own ``ray start --block`` process (and its process group),
never with ``ray stop``, which kills every Ray process of the user on the machine.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from records import names as N
from study.preflight import PreflightError
from study.ray_setup import TOKEN_NOTICE, init_ray, parse_address
from tests.study_helpers import ROOT, run_study, study_runs

RAY = str(Path(sys.executable).with_name("ray"))

DRIVER = """
import json, os, sys, time
import ray
import ray.tune  # study.run imports Ray (through Tune) before it starts it
from study.preflight import PreflightError
from study.ray_setup import init_ray, quiet_token_notice
address = None if sys.argv[1] == "-" else sys.argv[1]
num_cpus = None if sys.argv[2] == "-" else int(sys.argv[2])
start = time.monotonic()
try:
    init_ray(address, num_cpus, timeout_s=5.0)
except PreflightError as exc:
    print(f"error: {exc}", file=sys.stderr)
    sys.exit(2)
seconds = time.monotonic() - start

@ray.remote(num_cpus=1)
class Adder:
    def add(self, refs):
        return ray.get(refs[0]) + 1  # an object owned by the driver: the worker calls back to it

value = ray.get(Adder.remote().add.remote([ray.put(41)]), timeout=60)
print(json.dumps({"value": value, "cpus": ray.cluster_resources().get("CPU"),
                  "gcs": ray.get_runtime_context().gcs_address, "mode": os.environ.get("RAY_AUTH_MODE"),
                  "notices_dropped": quiet_token_notice(), "seconds": seconds}))
ray.shutdown()
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def clean_env(home: Path, **extra: str) -> dict[str, str]:
    """This environment without any RAY_* variable, with ``home`` as HOME and ``extra`` added."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    return {**env, "HOME": str(home), "PYTHONPATH": str(ROOT), **extra}


@dataclass
class Cluster:
    """A head node started by ``ray start --head --block``."""

    address: str
    """``127.0.0.1:PORT`` of its GCS."""
    tmp_root: Path
    """Its ``--temp-dir`` is ``tmp_root / "ray"``: ``RAY_TMPDIR=tmp_root`` makes it the last ``ray start`` cluster."""
    process: subprocess.Popen
    """The blocking ``ray start``; its process group holds the cluster's processes."""
    log: Path
    """Output of ``ray start``."""


def start_head(base: Path, name: str, env: dict[str, str], num_cpus: int) -> Cluster:
    port = free_port()
    tmp_root = base / name
    log = base / f"{name}.log"
    with open(log, "w") as out:
        process = subprocess.Popen(
            [RAY, "start", "--head", "--block", f"--port={port}", "--node-ip-address=127.0.0.1",
             f"--num-cpus={num_cpus}", "--include-dashboard=false", "--disable-usage-stats",
             f"--temp-dir={tmp_root / 'ray'}"],
            stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    return Cluster(f"127.0.0.1:{port}", tmp_root, process, log)


def wait_started(cluster: Cluster, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while "Ray runtime started" not in cluster.log.read_text():
        assert cluster.process.poll() is None, cluster.log.read_text()[-3000:]
        assert time.monotonic() < deadline, f"ray start did not finish in {timeout:.0f} s"
        time.sleep(0.2)


def stop_head(cluster: Cluster) -> None:
    """SIGTERM to ``ray start --block`` stops the node's processes; then its process group is killed."""
    if cluster.process.poll() is None:
        cluster.process.send_signal(signal.SIGTERM)
        try:
            cluster.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(cluster.process.pid, signal.SIGKILL)  # anything of this cluster still left
    except ProcessLookupError:
        pass
    cluster.process.wait()


@dataclass
class Clusters:
    with_token: Cluster
    without_auth: Cluster
    token: str
    """The token cluster's token."""
    token_home: Path
    """A HOME whose ~/.ray/auth_token holds it (written by ``ray get-auth-token --generate``)."""
    base: Path
    """A short folder for homes and Ray's temp dirs (Ray's socket paths must stay under 107 bytes)."""


@pytest.fixture(scope="module")
def clusters() -> Iterator[Clusters]:
    base = Path(tempfile.mkdtemp(prefix="rt", dir="/tmp"))
    token_home = base / "home-token"
    token_home.mkdir()
    generated = subprocess.run([RAY, "get-auth-token", "--generate"], capture_output=True, text=True,
                               env=clean_env(token_home), timeout=120)
    assert generated.returncode == 0, generated.stderr
    token = generated.stdout.strip()
    assert (token_home / ".ray" / "auth_token").read_text().strip() == token and len(token) >= 32
    (base / "home-off").mkdir()
    heads = [start_head(base, "tok", clean_env(token_home, RAY_AUTH_MODE="token"), num_cpus=2),
             start_head(base, "off", clean_env(base / "home-off", RAY_AUTH_MODE="disabled"), num_cpus=1)]
    try:
        for head in heads:
            wait_started(head)
        yield Clusters(heads[0], heads[1], token, token_home, base)
    finally:
        for head in heads:
            stop_head(head)
        shutil.rmtree(base, ignore_errors=True)


def drive(address: str | None, env: dict[str, str], num_cpus: int | None = None,
          timeout: float = 180) -> tuple[subprocess.CompletedProcess, float]:
    """Run DRIVER (init_ray, then an actor) in a subprocess; (result, wall seconds)."""
    start = time.monotonic()
    result = subprocess.run([sys.executable, "-c", DRIVER, address or "-", "-" if num_cpus is None else str(num_cpus)],
                            capture_output=True, text=True, env=env, cwd=ROOT, timeout=timeout)
    return result, time.monotonic() - start


def report(result: subprocess.CompletedProcess) -> dict:
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def assert_fast_one_line_error(result: subprocess.CompletedProcess, seconds: float, *fragments: str) -> None:
    assert result.returncode == 2, result.stdout[-2000:] + result.stderr[-3000:]
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr[-3000:]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert seconds < 20, f"took {seconds:.1f} s"  # Python and Ray imports included; Ray's own retries take 20 s+


def assert_quiet(result: subprocess.CompletedProcess) -> None:
    for noise in ("Traceback", "InvalidAuthToken", "Token authentication", "View the dashboard", "Connected to Ray"):
        assert noise not in result.stderr + result.stdout, result.stderr[-3000:]


# ------------------------------------------------------------------------------ token cluster
@pytest.mark.parametrize("source", ["default path", "RAY_AUTH_TOKEN_PATH", "RAY_AUTH_TOKEN"])
def test_a_driver_finds_the_token_where_ray_documents_it(clusters: Clusters, source: str) -> None:
    empty_home = clusters.base / f"home-empty-{source.replace(' ', '-')}"
    empty_home.mkdir(exist_ok=True)
    env = {"default path": clean_env(clusters.token_home),
           "RAY_AUTH_TOKEN_PATH": clean_env(empty_home, RAY_AUTH_TOKEN_PATH=str(clusters.token_home / ".ray" / "auth_token")),
           "RAY_AUTH_TOKEN": clean_env(empty_home, RAY_AUTH_TOKEN=clusters.token)}[source]
    result, _ = drive(clusters.with_token.address, env)
    out = report(result)
    assert out["value"] == 42 and out["cpus"] == 2.0 and out["mode"] == "token"
    assert out["seconds"] < 20
    assert_quiet(result)
    assert not (empty_home / ".ray").exists()  # nothing written into a driver's home


def test_a_driver_without_the_token_fails_fast_with_one_line(clusters: Clusters) -> None:
    home = clusters.base / "home-none"
    home.mkdir(exist_ok=True)
    result, seconds = drive(clusters.with_token.address, clean_env(home))
    assert_fast_one_line_error(result, seconds, f"the Ray cluster at {clusters.with_token.address} requires token "
                               "authentication and no token was found here", "`ray get-auth-token` on the head node")
    assert not (home / ".ray").exists()


def test_a_wrong_token_fails_fast_with_one_line(clusters: Clusters) -> None:
    home = clusters.base / "home-wrong"
    home.mkdir(exist_ok=True)
    result, seconds = drive(clusters.with_token.address, clean_env(home, RAY_AUTH_TOKEN="0" * 64))
    assert_fast_one_line_error(result, seconds, "rejected the token from RAY_AUTH_TOKEN: it is not that "
                               "cluster's token", "`ray get-auth-token`")
    # An unreadable RAY_AUTH_TOKEN_PATH would make Ray abort the process: it is named instead.
    result, seconds = drive(clusters.with_token.address, clean_env(home, RAY_AUTH_TOKEN_PATH=str(home / "missing")))
    assert_fast_one_line_error(result, seconds, f"RAY_AUTH_TOKEN_PATH={home / 'missing'} cannot be read")


def test_auth_disabled_by_hand_against_a_token_cluster_fails_fast(clusters: Clusters) -> None:
    result, seconds = drive(clusters.with_token.address, clean_env(clusters.token_home, RAY_AUTH_MODE="disabled"))
    assert_fast_one_line_error(result, seconds, "requires token authentication, but RAY_AUTH_MODE=disabled "
                               "is set here: unset it")


def test_the_study_runs_on_the_token_cluster(clusters: Clusters, tmp_path: Path) -> None:
    work = tmp_path / "work"
    work.mkdir()
    store = tmp_path / "tracking"  # --tracking-uri: MLflow somewhere other than the working directory
    store.mkdir()
    # RAY_AUTH_MODE=token: study.run's own ray.init needs it for an explicit address; with init_ray wired
    # in, the mode is found from the cluster and the setting is merely consistent with it.
    env = clean_env(Path.home(), RAY_AUTH_MODE="token",
                    RAY_AUTH_TOKEN_PATH=str(clusters.token_home / ".ray" / "auth_token"))
    result = run_study(str(ROOT / "search_spaces" / "cartpole.py"), "--smoke", "--stage", "threshold",
                       "--address", clusters.with_token.address, "--tracking-uri",
                       f"sqlite:///{store / 'mlflow.db'}", cwd=work, env=env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "InvalidAuthToken" not in result.stderr and "Token authentication" not in result.stderr
    assert not (work / "mlflow.db").exists()
    runs = study_runs(store, "cartpole-smoke")
    assert len(runs[N.ROLE_TRIAL]) == 4 and len(runs[N.ROLE_STAGE]) == 1
    assert all(r.info.status == "FINISHED" for r in runs[N.ROLE_TRIAL])


# --------------------------------------------------------------------------- cluster without auth
def test_a_cluster_without_authentication_still_works(clusters: Clusters) -> None:
    # This driver has a token (its home holds one) that the cluster does not use: it runs without.
    result, _ = drive(clusters.without_auth.address, clean_env(clusters.token_home))
    out = report(result)
    assert out["value"] == 42 and out["cpus"] == 1.0 and out["mode"] == "disabled"
    assert_quiet(result)
    # A driver forced into token mode would lose its actors there (Ray needs one mode on both sides).
    result, seconds = drive(clusters.without_auth.address, clean_env(clusters.token_home, RAY_AUTH_MODE="token"))
    assert_fast_one_line_error(result, seconds, "runs without token authentication, but RAY_AUTH_MODE=token "
                               "is set here")


# ----------------------------------------------------------------------------------------- local
def test_the_local_ray_is_new_authenticated_and_quiet(clusters: Clusters) -> None:
    home = clusters.base / "home-local"
    home.mkdir(exist_ok=True)
    # RAY_TMPDIR: the token cluster is now "the last cluster `ray start` started here", which a plain
    # ray.init() would join; the study's local Ray must be its own.
    result, _ = drive(None, clean_env(home, RAY_TMPDIR=str(clusters.with_token.tmp_root)), num_cpus=1)
    out = report(result)
    assert out["value"] == 42 and out["cpus"] == 1.0 and out["mode"] == "token"
    assert parse_address(out["gcs"])[1] != parse_address(clusters.with_token.address)[1]
    assert out["notices_dropped"] == 1  # Ray did print its notice; the filter took it
    assert TOKEN_NOTICE not in result.stderr
    assert_quiet(result)
    token_file = home / ".ray" / "auth_token"
    assert token_file.stat().st_mode & 0o777 == 0o600 and len(token_file.read_text()) == 64


# --------------------------------------------------------------------------- no cluster needed
def test_unreachable_and_malformed_addresses_fail_at_once() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.monotonic()
    with pytest.raises(PreflightError, match=rf"^cannot reach a Ray cluster at 127.0.0.1:{port}: connection "
                                             rf"refused; is `ray start --head --port={port}` running on 127.0.0.1\?$"):
        init_ray(f"127.0.0.1:{port}", None)
    assert time.monotonic() - start < 2
    for bad in ("head-node", "10.0.0.1:port", ":6379", "10.0.0.1:70000"):
        with pytest.raises(PreflightError, match=r"is not HOST:PORT; use the address `ray start --head` prints"):
            init_ray(bad, None)
    with pytest.raises(PreflightError, match=r"--num-cpus 4 sets the size of a local Ray; .*drop --num-cpus"):
        init_ray("127.0.0.1:6379", 4)
    for bad_cpus in (0, -1):
        with pytest.raises(PreflightError, match=rf"--num-cpus must be an integer >= 1, got {bad_cpus}"):
            init_ray(None, bad_cpus)
