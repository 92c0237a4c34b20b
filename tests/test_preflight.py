"""Fast, clear failures before Ray starts (study.preflight), with real files, sqlite, MLflow and processes.

Unwritable files and folders: the tests may run as root, which ignores file mode bits. Such checks run
in a subprocess that drops CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH and CAP_FOWNER from its capability
bounding set (prctl), so that root obeys the mode bits like any user; they skip only when that is not
possible here. Paths under /proc, which nobody can create, need no such help.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from study.spec import load_study
from study.preflight import (
    PROBE_EXPERIMENT,
    PROBE_TAG,
    PreflightError,
    check_env_id,
    check_storage_path,
    check_tracking_uri,
    existing_file,
    positive_int,
    study_lock,
)
from tests.study_helpers import ROOT

MLFLOW = str(Path(sys.executable).with_name("mlflow"))
PR_CAPBSET_DROP = 24  # linux/prctl.h
DAC_CAPS = (1, 2, 3)  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH, CAP_FOWNER (linux/capability.h)


def child_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def _drop_dac_caps() -> None:
    """preexec_fn: without these capabilities in the bounding set, root's next exec obeys mode bits."""
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in DAC_CAPS:
        if libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP) failed")


def _drop_dac_caps_if_possible() -> None:
    try:
        _drop_dac_caps()
    except OSError:
        pass  # the tests that need it skip (mode_bits_apply)


def run_unprivileged(code: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """Run ``code`` in a Python subprocess that file mode bits apply to (root: DAC capabilities dropped)."""
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          env=child_env(), timeout=timeout, cwd=ROOT,
                          preexec_fn=_drop_dac_caps if os.geteuid() == 0 else None)


@pytest.fixture(scope="module")
def mode_bits_apply(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Skip unless a subprocess here really cannot write a read-only file (see the module docstring)."""
    folder = tmp_path_factory.mktemp("modebits")
    target = folder / "read-only.txt"
    target.write_text("x")
    target.chmod(0o444)
    try:
        probe = run_unprivileged(f"open({str(target)!r}, 'a')")
    except (OSError, subprocess.SubprocessError) as exc:
        pytest.skip(f"running as root and cannot drop CAP_DAC_OVERRIDE for a subprocess ({exc}); "
                    f"root would write any file")
    if probe.returncode == 0:
        pytest.skip("a subprocess here can write a mode-444 file (root with capabilities that cannot be "
                    "dropped); no unwritable file can be made")
    assert "PermissionError" in probe.stderr


CHECK_IN_CHILD = """
import sys
from study.preflight import PreflightError, {function}
try:
    {function}({argument!r})
except PreflightError as exc:
    print(f"error: {{exc}}", file=sys.stderr)
    sys.exit(2)
print("passed")
"""


def check_unprivileged(function: str, argument: str) -> subprocess.CompletedProcess:
    return run_unprivileged(CHECK_IN_CHILD.format(function=function, argument=argument))


def assert_one_error_line(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.fixture(scope="module")
def mlflow_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One real MLflow sqlite store for the module (a schema takes seconds to create); tests copy it."""
    path = tmp_path_factory.mktemp("store") / "mlflow.db"
    check_tracking_uri(f"sqlite:///{path}")
    return path


# ------------------------------------------------------------------------------------ sqlite stores
def test_a_fresh_sqlite_store_is_created_with_its_folder(mlflow_db: Path) -> None:
    from mlflow.tracking import MlflowClient

    tables = {r[0] for r in sqlite3.connect(mlflow_db).execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"alembic_version", "experiments", "runs", "metrics"} <= tables
    assert [e.name for e in MlflowClient(f"sqlite:///{mlflow_db}").search_experiments()] == ["Default"]
    assert mlflow_db.with_name("mlflow.db.lock").exists()  # the schema lock beside it


def test_existing_store_missing_folder_and_empty_file_pass(mlflow_db: Path, tmp_path: Path) -> None:
    check_tracking_uri(f"sqlite:///{mlflow_db}")  # an up-to-date store: verified, nothing to create
    empty = tmp_path / "new" / "deeper" / "empty.db"
    empty.parent.mkdir(parents=True)
    empty.touch()  # MLflow fills an empty file
    check_tracking_uri(f"sqlite:///{empty}")
    assert empty.stat().st_size > 0


def test_files_that_are_not_mlflow_stores_are_named(tmp_path: Path) -> None:
    junk = tmp_path / "notes.db"
    junk.write_text("not a database")
    with pytest.raises(PreflightError, match=r"notes.db is not an SQLite database"):
        check_tracking_uri(f"sqlite:///{junk}")
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE inventory (item TEXT)")
    with pytest.raises(PreflightError, match=r"other.db is an SQLite database but not an MLflow store \(its tables: inventory\)"):
        check_tracking_uri(f"sqlite:///{other}")
    (tmp_path / "dir.db").mkdir()
    with pytest.raises(PreflightError, match=r"dir.db exists but is not a file"):
        check_tracking_uri(f"sqlite:///{tmp_path / 'dir.db'}")


def test_a_folder_nobody_can_create_fails_in_one_line() -> None:
    with pytest.raises(PreflightError, match=r"^cannot create the folder /proc/no-such-study for the MLflow "
                                             r"database mlflow.db: [^\n]+$"):
        check_tracking_uri("sqlite:////proc/no-such-study/mlflow.db")


def test_a_read_only_database_fails_in_one_line(mode_bits_apply: None, mlflow_db: Path, tmp_path: Path) -> None:
    db = tmp_path / "mlflow.db"
    shutil.copy(mlflow_db, db)
    db.chmod(0o444)
    start = time.monotonic()
    result = check_unprivileged("check_tracking_uri", f"sqlite:///{db}")
    assert_one_error_line(result, f"the MLflow database {db} is not writable", "readonly")
    assert time.monotonic() - start < 20


def test_an_unwritable_folder_fails_in_one_line(mode_bits_apply: None, tmp_path: Path) -> None:
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        result = check_unprivileged("check_tracking_uri", f"sqlite:///{locked / 'mlflow.db'}")
        assert_one_error_line(result, f"the folder {locked} for the MLflow database mlflow.db is not writable",
                              "Permission denied")
        result = check_unprivileged("check_tracking_uri", f"sqlite:///{locked / 'sub' / 'mlflow.db'}")
        assert_one_error_line(result, f"cannot create the folder {locked / 'sub'}", "Permission denied")
    finally:
        locked.chmod(0o755)


RACE_CHILD = """
import sys, time
from pathlib import Path
import mlflow.tracking  # imported before the barrier: both processes then reach the check together
from study.preflight import check_tracking_uri
ready, go, uri = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
ready.touch()
while not go.exists():
    time.sleep(0.001)
check_tracking_uri(uri)
print("created", flush=True)
"""


def test_two_processes_creating_one_fresh_store_both_succeed(tmp_path: Path) -> None:
    # Without the schema lock this collides in MLflow's migration ("duplicate column name", alembic
    # "expected to match one row"): see docs/cluster.md for the measured rate.
    uri = f"sqlite:///{tmp_path / 'shared' / 'mlflow.db'}"
    go = tmp_path / "go"
    children = [subprocess.Popen([sys.executable, "-c", RACE_CHILD, str(tmp_path / f"ready{i}"), str(go), uri],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env())
                for i in range(2)]
    deadline = time.monotonic() + 60
    while not all((tmp_path / f"ready{i}").exists() for i in range(2)):
        assert time.monotonic() < deadline and all(c.poll() is None for c in children), "children did not start"
        time.sleep(0.01)
    go.touch()
    outputs = [c.communicate(timeout=120) for c in children]
    for child, (out, err) in zip(children, outputs):
        assert child.returncode == 0 and "created" in out, err[-2000:]
    from mlflow.tracking import MlflowClient

    with sqlite3.connect(tmp_path / "shared" / "mlflow.db") as db:
        assert db.execute("SELECT count(*) FROM alembic_version").fetchone() == (1,)
    assert [e.name for e in MlflowClient(uri).search_experiments()] == ["Default"]


def test_other_tracking_uris_name_what_is_supported() -> None:
    for uri in ("file:///tmp/mlruns", "./mlruns"):
        with pytest.raises(PreflightError, match=r"is a file store, which MLflow refuses"):
            check_tracking_uri(uri)
    with pytest.raises(PreflightError, match=r"scheme 'ftp'; supported: sqlite:///PATH .*http://HOST:PORT"):
        check_tracking_uri("ftp://example.org/store")
    with pytest.raises(PreflightError, match=r"scheme 'postgresql'.*run `mlflow server --backend-store-uri postgresql"):
        check_tracking_uri("postgresql://user@db/mlflow")
    for uri in ("sqlite://", "sqlite:///:memory:"):
        with pytest.raises(PreflightError, match=r"in-memory database"):
            check_tracking_uri(uri)
    with pytest.raises(PreflightError, match=r"names no host"):
        check_tracking_uri("http:///path")


# ------------------------------------------------------------------------------- tracking servers
def _listener(backlog: int) -> socket.socket:
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(backlog)
    return server


def _timed_failure(uri: str, timeout_s: float) -> tuple[str, float]:
    start = time.monotonic()
    with pytest.raises(PreflightError) as info:
        check_tracking_uri(uri, timeout_s=timeout_s)
    return str(info.value), time.monotonic() - start


def test_a_closed_port_fails_at_once() -> None:
    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    message, seconds = _timed_failure(f"http://127.0.0.1:{port}", 5.0)
    assert seconds < 2 and "\n" not in message
    assert message == (f"cannot connect to the MLflow server http://127.0.0.1:{port}: connection refused "
                       f"(is `mlflow server` running there, on that port?)")


def test_a_black_holed_address_fails_after_the_timeout() -> None:
    # A listener whose accept queue is full: the kernel drops further SYNs, as a black-holed address does.
    server = _listener(0)
    filler = socket.create_connection(server.getsockname())
    try:
        try:
            socket.create_connection(server.getsockname(), timeout=0.5).close()
            pytest.skip("this kernel takes a connection beyond a full accept queue; no local black hole")
        except ConnectionRefusedError:
            pytest.skip("this kernel refuses connections beyond a full accept queue (tcp_abort_on_overflow)")
        except socket.timeout:
            pass  # SYNs are dropped: a black hole
        message, seconds = _timed_failure(f"http://127.0.0.1:{server.getsockname()[1]}", 1.0)
    finally:
        filler.close()
        server.close()
    assert 0.9 < seconds < 4 and "\n" not in message
    assert message.startswith("no answer from the MLflow server") and "within 1 s (connect timeout" in message


def test_a_server_that_never_answers_fails_after_the_timeout() -> None:
    server = _listener(8)  # connections are accepted by the kernel; nothing ever answers them
    try:
        message, seconds = _timed_failure(f"http://127.0.0.1:{server.getsockname()[1]}", 1.0)
    finally:
        server.close()
    assert 0.9 < seconds < 4 and "\n" not in message
    assert "accepted the connection but did not answer /health within 1 s" in message


def test_a_non_routable_address_fails_within_seconds() -> None:
    # On an open network 10.255.255.1 black-holes (connect timeout); where a proxy intercepts all
    # outbound traffic (as on the development machine) it answers 404. Either is one line within seconds.
    message, seconds = _timed_failure("http://10.255.255.1:5000", 2.0)
    assert seconds < 5 and "\n" not in message
    assert "http://10.255.255.1:5000" in message


# ------------------------------------------------------------------------------------------ storage
def test_storage_is_created_and_uris_are_not_probed(tmp_path: Path) -> None:
    target = tmp_path / "a" / "ray_results"
    check_storage_path(str(target))
    assert target.is_dir() and list(target.iterdir()) == []  # the probe file is gone
    # Resolved as Tune resolves them (pyarrow), never written to; with its region an s3 URI needs no network.
    check_storage_path("s3://bucket-that-does-not-exist/results?region=us-east-1")
    check_storage_path("gs://bucket-that-does-not-exist/results")
    check_storage_path(f"file://{tmp_path}/uri_results")
    assert not (tmp_path / "uri_results").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(PreflightError, match=r"file \(for Tune's storage \(--storage-path\)\) exists but is not a folder"):
        check_storage_path(str(tmp_path / "file"))
    with pytest.raises(PreflightError, match=r"^cannot create the folder /proc/ray_results for Tune's storage"):
        check_storage_path("/proc/ray_results")
    with pytest.raises(PreflightError, match=r"--storage-path is empty"):
        check_storage_path(" ")


def test_a_uri_pyarrow_cannot_resolve_fails_in_one_line() -> None:
    with pytest.raises(PreflightError, match=r"^--storage-path foo://bucket/x: pyarrow \(which Tune uses\) cannot "
                                             r"resolve it: Unrecognized filesystem type in URI: foo://bucket/x$"):
        check_storage_path("foo://bucket/x")


def test_an_unwritable_storage_folder_fails_in_one_line(mode_bits_apply: None, tmp_path: Path) -> None:
    locked = tmp_path / "results"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        assert_one_error_line(check_unprivileged("check_storage_path", str(locked)),
                              f"the folder {locked} for Tune's storage (--storage-path) is not writable")
        assert_one_error_line(check_unprivileged("check_storage_path", str(locked / "stage")),
                              f"cannot create the folder {locked / 'stage'}")
    finally:
        locked.chmod(0o755)


# ----------------------------------------------------------------------------------------- env ids
def test_registered_ids_pass_and_misspellings_name_the_closest() -> None:
    for env_id in ("CartPole-v1", "Hopper-v5", "LunarLander-v3"):
        check_env_id(env_id)
    with pytest.raises(PreflightError, match=r"^env_id 'CartPole-v9' is not a registered gymnasium environment; "
                                             r"closest registered: CartPole-v1"):
        check_env_id("CartPole-v9")
    with pytest.raises(PreflightError, match=r"'hoper-v5' .*closest registered: Hopper-v5"):
        check_env_id("hoper-v5")
    with pytest.raises(PreflightError, match=r"'Zzyzx-v0' .*lists the registered ids"):
        check_env_id("Zzyzx-v0")


def test_a_misspelled_id_without_a_preset_passes_the_spec_but_not_the_check(tmp_path: Path) -> None:
    study = tmp_path / "study.py"
    study.write_text('STUDY = {"name": "typo", "env_id": "CartPoel-v1", "preset": None,\n'
                     '         "threshold": {"budget_steps": 4096, "p_grid": [1.0], "seeds": [0]}}\n')
    spec = load_study(study)  # spec.py checks keys and values, not the id, when no preset names it
    with pytest.raises(PreflightError, match=r"'CartPoel-v1' .*closest registered: CartPole-v1"):
        check_env_id(spec.env_id)


def test_the_env_check_does_not_import_mujoco() -> None:
    code = ("import sys; from study.preflight import check_env_id; check_env_id('Hopper-v5'); "
            "print(sorted(m for m in ('mujoco', 'Box2D', 'torch') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=child_env(), timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "[]", done.stdout + done.stderr


# --------------------------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m study.run")
    parser.add_argument("file", type=existing_file)
    parser.add_argument("--num-cpus", type=positive_int, default=None)
    return parser


def test_cli_validators_are_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    study = tmp_path / "s.py"
    study.write_text("STUDY = {}\n")
    args = _parser().parse_args([str(study), "--num-cpus", "3"])
    assert args.num_cpus == 3 and args.file == study
    cases = [([str(study), "--num-cpus", "0"], "argument --num-cpus: expected an integer >= 1, got 0"),
             ([str(study), "--num-cpus", "-1"], "argument --num-cpus: expected an integer >= 1, got -1"),
             ([str(study), "--num-cpus", "two"], "argument --num-cpus: expected an integer >= 1, got 'two'"),
             ([str(tmp_path)], f"argument file: '{tmp_path}' is a directory, not a search-space file"),
             ([str(tmp_path / "nope.py")], f"argument file: no such file: '{tmp_path / 'nope.py'}'")]
    for argv, expected in cases:
        with pytest.raises(SystemExit) as exit_info:
            _parser().parse_args(argv)
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert f"python -m study.run: error: {expected}" in err, err


# -------------------------------------------------------------------------------------- study lock
HOLDER = """
import sys, time
from study.preflight import study_lock
with study_lock(sys.argv[1], sys.argv[2]):
    print("locked", flush=True)
    time.sleep(120)
"""

CONTENDER = """
import sys
from study.preflight import PreflightError, study_lock
try:
    with study_lock(sys.argv[1], sys.argv[2]):
        print("locked")
except PreflightError as exc:
    print(f"error: {exc}", file=sys.stderr)
    sys.exit(2)
"""


def test_a_second_study_is_refused_and_a_killed_holder_does_not_block(tmp_path: Path) -> None:
    storage = str(tmp_path / "ray_results")
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, storage, "hopper"], stdout=subprocess.PIPE,
                              text=True, env=child_env())
    try:
        assert holder.stdout.readline().strip() == "locked"
        second = subprocess.run([sys.executable, "-c", CONTENDER, storage, "hopper"], capture_output=True,
                                text=True, env=child_env(), timeout=60)
        assert_one_error_line(second, f"study 'hopper' is already running with the storage {storage} ",
                              f"pid {holder.pid} on host {socket.gethostname()}, started ")
        other = subprocess.run([sys.executable, "-c", CONTENDER, storage, "cartpole"], capture_output=True,
                               text=True, env=child_env(), timeout=60)
        assert other.returncode == 0 and other.stdout.strip() == "locked"  # another name: its own lock
    finally:
        holder.kill()
        holder.wait()
    lock_file = Path(storage) / "hopper" / ".lock"
    assert json.loads(lock_file.read_text())["pid"] == holder.pid  # the dead holder's line is still there
    third = subprocess.run([sys.executable, "-c", CONTENDER, storage, "hopper"], capture_output=True,
                           text=True, env=child_env(), timeout=60)
    assert third.returncode == 0 and third.stdout.strip() == "locked", third.stderr


def test_the_lock_is_released_on_exceptions_and_uris_take_none(tmp_path: Path) -> None:
    storage = str(tmp_path)
    with pytest.raises(RuntimeError, match="trial crashed"):
        with study_lock(storage, "s") as path:
            assert path == tmp_path / "s" / ".lock" and json.loads(path.read_text())["pid"] == os.getpid()
            raise RuntimeError("trial crashed")
    assert (tmp_path / "s" / ".lock").read_text() == ""
    with study_lock(storage, "s"):
        # A second lock of the same file is refused in the same process too (flock is per open file).
        with pytest.raises(PreflightError, match=rf"study 's' is already running .*pid {os.getpid()}"):
            with study_lock(storage, "s"):
                pass
    with study_lock("s3://bucket/results", "s") as path:
        assert path is None
    for bad in ("", "a/b", ".."):
        with pytest.raises(PreflightError, match=r"cannot name a folder"):
            with study_lock(storage, bad):
                pass


# ------------------------------------------------------- a real MLflow server (booted meanwhile)
@pytest.fixture(scope="module", autouse=True)
def mlflow_server(tmp_path_factory: pytest.TempPathFactory):
    """A real ``mlflow server`` on loopback, its sqlite store in a folder of its own, started without
    DAC capabilities when root (so that a read-only folder stops its writes). Yields a function that
    waits until it answers and returns (uri, folder).

    Autouse: it boots (about 10 s) while the module's other tests run; the tests that use it are last.
    """
    folder = tmp_path_factory.mktemp("server")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = open(folder / "server.log", "w")
    env = {**child_env(), "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}  # no job-runner processes
    server = subprocess.Popen([MLFLOW, "server", "--backend-store-uri", f"sqlite:///{folder / 'mlflow.db'}",
                               "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
                              stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                              preexec_fn=_drop_dac_caps_if_possible if os.geteuid() == 0 else None)
    uri = f"http://127.0.0.1:{port}"

    def ready() -> tuple[str, Path]:
        import requests

        deadline = time.monotonic() + 120
        while True:
            assert server.poll() is None, (folder / "server.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "mlflow server did not start in 120 s"
            try:
                if requests.get(f"{uri}/health", timeout=1).status_code == 200:
                    return uri, folder
            except requests.RequestException:
                pass
            time.sleep(0.2)

    try:
        yield ready
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
        log.close()


def test_a_real_mlflow_server_passes_and_takes_the_probe_write(mlflow_server) -> None:
    from mlflow.tracking import MlflowClient

    uri, _ = mlflow_server()
    start = time.monotonic()
    check_tracking_uri(uri)
    first = MlflowClient(uri).get_experiment_by_name(PROBE_EXPERIMENT)
    assert first is not None and first.lifecycle_stage == "active" and PROBE_TAG in first.tags
    MlflowClient(uri).delete_experiment(first.experiment_id)
    check_tracking_uri(uri)  # the same experiment again, restored
    again = MlflowClient(uri).get_experiment_by_name(PROBE_EXPERIMENT)
    assert again.experiment_id == first.experiment_id and again.lifecycle_stage == "active"
    assert time.monotonic() - start < 15


def test_a_server_that_refuses_writes_fails_in_one_line(mode_bits_apply: None, mlflow_server) -> None:
    uri, folder = mlflow_server()
    check_tracking_uri(uri)  # the probe experiment exists: what follows is a write, nothing else
    folder.chmod(0o555)  # sqlite cannot create its journal: every write of the server fails
    try:
        message, seconds = _timed_failure(uri, 5.0)
    finally:
        folder.chmod(0o755)
    assert seconds < 5 and "\n" not in message
    assert message.startswith(f"the MLflow server {uri} did not accept a write (HTTP ")
    assert "readonly database" in message or "unable to open database file" in message
    check_tracking_uri(uri)  # writable again


def _schema(db: Path) -> tuple[list, list]:
    """Every table and index with its definition's lines as a set (MLflow's own migrations write a
    table's constraints in an order that varies from run to run, Python's string hashing being
    randomised), and the alembic head."""
    with sqlite3.connect(db) as connection:
        rows = connection.execute("SELECT type, name, sql FROM sqlite_master WHERE name NOT LIKE 'sqlite_%'")
        tables = sorted((kind, name, frozenset(line.strip().rstrip(",") for line in (sql or "").splitlines()))
                        for kind, name, sql in rows)
        return tables, connection.execute("SELECT version_num FROM alembic_version").fetchall()


def test_a_store_copied_from_the_cached_empty_schema_is_the_store_mlflow_builds(tmp_path: Path, monkeypatch) -> None:
    """records.store.new_sqlite_store: the copy has MLflow's own schema at its alembic head, a Default
    experiment of its own and takes writes; a cache folder that cannot be written falls back to MLflow's
    migrations (same schema); the template is built once and reused."""
    from mlflow.tracking import MlflowClient

    from records.store import CACHE_ENV, empty_store_template, new_sqlite_store

    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    own = tmp_path / "own.db"
    MlflowClient(f"sqlite:///{own}").search_experiments()  # MLflow's migrations, no template
    template = empty_store_template()
    assert template is not None and template.parent == tmp_path / "cache"
    built = template.stat().st_mtime_ns
    copied = tmp_path / "copied.db"
    new_sqlite_store(copied)
    assert _schema(copied) == _schema(own)
    assert empty_store_template() == template and template.stat().st_mtime_ns == built  # reused, not rebuilt
    with sqlite3.connect(template) as connection:  # the template itself holds no experiment
        assert connection.execute("SELECT count(*) FROM experiments").fetchone() == (0,)
    client = MlflowClient(f"sqlite:///{copied}")
    assert [e.name for e in client.search_experiments()] == ["Default"]
    run = client.create_run(client.create_experiment("x"))
    client.log_metric(run.info.run_id, "m", 1.0, step=3)
    assert [(m.step, m.value) for m in client.get_metric_history(run.info.run_id, "m")] == [(3, 1.0)]

    # The preflight's new store is such a copy; an unwritable cache folder: MLflow's own, the same schema.
    check_tracking_uri(f"sqlite:///{tmp_path / 'study' / 'mlflow.db'}")
    assert _schema(tmp_path / "study" / "mlflow.db") == _schema(own)
    monkeypatch.setenv(CACHE_ENV, "/proc/no-cache-here")
    assert empty_store_template() is None
    check_tracking_uri(f"sqlite:///{tmp_path / 'fallback' / 'mlflow.db'}")
    assert _schema(tmp_path / "fallback" / "mlflow.db") == _schema(own)


def test_the_driver_checks_an_env_and_holds_the_trainable_without_importing_torch() -> None:
    """A study's driver never trains: the preflight's environment check and the Tune trainable class it hands
    to Ray leave torch to the trial workers (about 2 CPU-seconds and 300 MiB saved at every study start).
    In a fresh interpreter, since this one has torch already; importing the trainer then brings torch in."""
    code = textwrap.dedent("""
        import sys
        import study.run, study.stages.tune, study.stages.threshold
        from study.preflight import check_env
        from trainables.tune_trainable import PPOTrainable
        check_env("CartPole-v1")
        check_env("Hopper-v5")
        assert "torch" not in sys.modules, sorted(m for m in sys.modules if m.startswith("torch"))[:5]
        from trainables.ppo.trainer import PPOTrainer, space_problem
        assert "torch" in sys.modules
    """)
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert result.returncode == 0, result.stderr[-2000:]
