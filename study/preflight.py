"""Checks that fail fast and clearly before Ray starts, and the study lock.

Every check raises ``PreflightError`` (a ``ValueError``) with a one-line message that the runner prints
as ``error: ...`` with exit code 2. Each takes a few seconds at most: nothing here waits on MLflow's or
Ray's own retry loops (MLflow's HTTP client retries an unreachable server for about four minutes).

- ``check_tracking_uri``: the MLflow store can be written before any trial runs. A new sqlite database
  gets its schema under a file lock beside it, so that two studies started together on a fresh path
  do not collide in MLflow's schema migration.
- ``check_storage_path``: Tune's local storage folder exists (or is created) and is writable.
- ``check_env_id``: the environment id is registered in gymnasium, whatever the preset.
- ``positive_int`` / ``existing_file``: argparse ``type=`` functions, so bad values are usage errors
  (the study file's own errors, a ``sys.exit`` in its code included, are ``study.spec.load_study``'s).
- ``study_lock``: one running study per storage folder and study name.
- ``claim_experiment``: one MLflow experiment per study: a study of the same name run with another Tune
  storage is refused (a resume from MLflow alone moves the study to the new storage).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import difflib
import errno
import fcntl
import json
import os
import socket
import sqlite3
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit



class PreflightError(ValueError):
    """A setting that cannot work; the message is one line naming the bad value and what is allowed."""


# ------------------------------------------------------------------------------------------ tracking
TRACKING_SCHEMES: tuple[str, ...] = ("sqlite", "http", "https")
"""Tracking URI schemes the study accepts: a local sqlite store or an MLflow tracking server."""
PROBE_EXPERIMENT = "study-preflight"
"""Experiment on an MLflow server that the write check tags (created on the first check)."""
PROBE_TAG = "preflight.checked_at"
"""Experiment tag the write check sets to the time of the check."""
SCHEMA_LOCK_WAIT_S = 120.0
"""How long a check waits for another process that is creating the same sqlite schema."""
SQLITE_HEADER = b"SQLite format 3\x00"
"""The first 16 bytes of every SQLite 3 database file (https://www.sqlite.org/fileformat.html)."""
MLFLOW_TABLES: tuple[str, ...] = ("alembic_version", "experiments", "runs")
"""Tables every MLflow sqlite store has (the first holds its schema revision)."""


def _one_line(exc: BaseException | str) -> str:
    """The first non-empty line of an exception's text (MLflow and SQLAlchemy messages run long)."""
    line = next((part.strip() for part in str(exc).splitlines() if part.strip()), "")
    if not line and isinstance(exc, BaseException):
        return type(exc).__name__
    return line


def check_tracking_uri(uri: str, timeout_s: float = 5.0) -> None:
    """Raise PreflightError unless the MLflow tracking store at ``uri`` can be written.

    ``sqlite:///PATH``: the database's folder exists (created if missing) and is writable (a probe file
    is written and removed; sqlite writes its journal there); an existing database file is writable and
    is an MLflow store or empty. The schema of a new (or empty) database is created here, under an
    exclusive ``fcntl.flock`` on ``PATH.lock`` beside it: MLflow's schema migration is not safe when two
    processes run it on the same fresh file at once (one fails with "duplicate column name" or an
    alembic error), so the first process creates it and the second waits, then finds it up to date. An
    out-of-date schema is reported with MLflow's upgrade hint.

    ``http(s)://HOST[:PORT][/PREFIX]``: the server answers ``GET /health`` within ``timeout_s`` (a closed
    port or a black-holed address fails in about ``timeout_s``, not after MLflow's retries), answers an
    experiments search (so it is an MLflow tracking server and takes the credentials in
    ``MLFLOW_TRACKING_USERNAME`` / ``_PASSWORD`` / ``_TOKEN``), and accepts a write: the experiment
    ``study-preflight`` is created on the first check (restored if deleted) and its tag
    ``preflight.checked_at`` set to the time of the check. That one small experiment is what the check
    leaves on a server; it proves the server's backend accepts writes without touching any study.

    Any other scheme is refused with the supported ones named; MLflow itself refuses ``file:`` stores
    and plain folders (its file store is in maintenance mode), and database URIs such as
    ``postgresql://`` belong behind ``mlflow server``.
    """
    scheme = urlsplit(uri).scheme.lower()
    if scheme == "sqlite":
        _check_sqlite(uri, timeout_s)
    elif scheme in ("http", "https"):
        _check_http(uri, timeout_s)
    elif scheme in ("", "file"):
        raise PreflightError(
            f"tracking URI {uri!r} is a file store, which MLflow refuses (its file store is in maintenance "
            f"mode); use sqlite:///PATH/mlflow.db for a local store or http(s)://HOST:PORT for an MLflow server")
    else:
        database = scheme.split("+")[0] in ("postgresql", "mysql", "mssql")
        hint = (f"; for a {scheme} database, run `mlflow server --backend-store-uri {scheme}://...` and pass "
                f"the server's http:// URI" if database else "")
        raise PreflightError(f"tracking URI {uri!r} has scheme '{scheme}'; supported: "
                             f"sqlite:///PATH (local store), http://HOST:PORT or https://HOST:PORT "
                             f"(MLflow server){hint}")


def sqlite_path(uri: str) -> Path:
    """The database file of a ``sqlite:///relative.db`` or ``sqlite:////abs/path.db`` URI (the record
    layer's rule, ``records.store.sqlite_path``); PreflightError for an in-memory database or another
    scheme: a study's runs would vanish with the process."""
    from records.store import SqliteUriError, sqlite_path as store_path

    try:
        return store_path(uri)
    except SqliteUriError as exc:
        raise PreflightError(str(exc)) from None


def _check_sqlite(uri: str, timeout_s: float) -> None:
    path = sqlite_path(uri)
    folder = path.parent
    _ensure_writable_folder(folder, f"the MLflow database {path.name}")
    if path.exists():
        _check_sqlite_file(path, timeout_s)
    with sqlite_schema_lock(path):
        if path.exists() and path.stat().st_size > 0:
            _open_store(uri, path)
        else:
            _create_store(path)


CREATING = ".creating-"
"""Infix of the temporary file a new database is built in (``.mlflow.db.creating-<pid>``)."""


def _create_store(path: Path) -> None:
    """Build a new MLflow database in a temporary file beside ``path``, then rename it into place.

    Called under the schema lock. A process killed while MLflow creates the schema (a few seconds of
    migrations) leaves only the temporary file, never a half-migrated ``path`` that every later run
    would trip over; temporary files of earlier, killed creators are removed here (nobody else can be
    creating one while this process holds the lock).
    """
    for stale in path.parent.glob(f".{path.name}{CREATING}*"):
        stale.unlink(missing_ok=True)
    tmp = path.with_name(f".{path.name}{CREATING}{os.getpid()}")
    try:
        try:  # a copy of the cached empty schema, opened by MLflow
            from records.store import new_sqlite_store

            new_sqlite_store(tmp)
        except Exception:  # noqa: BLE001 - whatever went wrong, MLflow's own creation below says it once
            tmp.unlink(missing_ok=True)
        _open_store(f"sqlite:///{tmp}", path)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _ensure_writable_folder(folder: Path, role: str) -> None:
    """Create ``folder`` (for ``role``, named in messages) if missing and write and remove a probe file in
    it; PreflightError if either fails."""
    if folder.exists() and not folder.is_dir():
        raise PreflightError(f"{folder} (for {role}) exists but is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PreflightError(f"cannot create the folder {folder} for {role}: {exc.strerror or exc}") from None
    try:
        # A real write, not os.access: root passes os.access whatever the mode bits, and a read-only
        # mount or a full disk only shows on writing.
        fd, probe = tempfile.mkstemp(prefix=".preflight-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise PreflightError(f"the folder {folder} for {role} is not writable: {exc.strerror or exc}") from None


def _check_sqlite_file(path: Path, timeout_s: float) -> None:
    """An existing database file: a writable SQLite file that is empty or an MLflow store."""
    if not path.is_file():
        raise PreflightError(f"the MLflow database {path} exists but is not a file")
    try:
        with open(path, "rb") as handle:
            header = handle.read(len(SQLITE_HEADER))
    except OSError as exc:
        raise PreflightError(f"cannot read the MLflow database {path}: {exc.strerror or exc}") from None
    if header and header != SQLITE_HEADER:
        raise PreflightError(f"{path} is not an SQLite database (MLflow's sqlite store); "
                             f"point --tracking-uri at a new file or an existing MLflow database")
    if not header:
        return  # an empty file: MLflow creates the schema in it
    try:
        # mode=rw: never create a file here; a write-protected file opens read-only and the write below fails.
        connection = sqlite3.connect(f"file:{path}?mode=rw", uri=True, timeout=timeout_s, isolation_level=None)
    except sqlite3.Error as exc:
        raise PreflightError(f"cannot open the MLflow database {path}: {exc}") from None
    try:
        tables = {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if tables and not set(MLFLOW_TABLES) <= tables:
            shown = ", ".join(sorted(tables)[:5]) + (", ..." if len(tables) > 5 else "")
            raise PreflightError(f"{path} is an SQLite database but not an MLflow store (its tables: {shown}); "
                                 f"point --tracking-uri at a new file or an existing MLflow database")
        # A write that is rolled back: BEGIN IMMEDIATE waits up to timeout_s for another writer; the
        # CREATE TABLE fails on a write-protected file (which sqlite opened read-only, where BEGIN alone
        # succeeds) or folder (the rollback journal is created beside the database).
        connection.execute("BEGIN IMMEDIATE")
        try:
            connection.execute("CREATE TABLE preflight_write_probe (x INTEGER)")
        finally:
            connection.execute("ROLLBACK")
    except sqlite3.OperationalError as exc:
        text = str(exc)
        if "locked" in text or "busy" in text:
            raise PreflightError(f"the MLflow database {path} stayed locked by another process for "
                                 f"{timeout_s:g} s; try again when it is idle") from None
        raise PreflightError(f"the MLflow database {path} is not writable: {text}") from None
    except sqlite3.DatabaseError as exc:
        raise PreflightError(f"{path} is not a usable SQLite database: {exc}") from None
    finally:
        connection.close()


@contextlib.contextmanager
def sqlite_schema_lock(path: Path, wait_s: float = SCHEMA_LOCK_WAIT_S) -> Iterator[Path]:
    """Hold an exclusive ``fcntl.flock`` on ``PATH.lock`` (beside the database) while the block runs.

    Waits up to ``wait_s`` for another holder (polling a non-blocking flock, because flock itself has
    no timeout), then raises PreflightError. The lock file stays: removing it while another process
    waits on it would let a third process lock a new file of the same name.
    """
    lock_path = path.with_name(path.name + ".lock")
    try:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise PreflightError(f"cannot create the lock file {lock_path}: {exc.strerror or exc}") from None
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                    raise PreflightError(f"cannot lock {lock_path}: {exc.strerror or exc}") from None
                if time.monotonic() > deadline:
                    raise PreflightError(f"another process has held {lock_path} for more than {wait_s:g} s "
                                         f"while creating the MLflow schema of {path}") from None
                time.sleep(0.05)
        yield lock_path
    finally:
        os.close(fd)  # closing the descriptor releases the flock


def _open_store(uri: str, path: Path) -> None:
    """Let MLflow create, migrate or verify the schema (and its Default experiment), as the study would."""
    from mlflow.tracking import MlflowClient

    try:
        MlflowClient(uri).search_experiments(max_results=1)
    except Exception as exc:  # noqa: BLE001 - MLflow, SQLAlchemy and alembic errors, all reported alike
        text = " ".join(str(exc).split())
        if "mlflow db upgrade" in text:
            raise PreflightError(f"the MLflow database {path} has an out-of-date schema; back it up, then "
                                 f"run: mlflow db upgrade {uri}") from None
        raise PreflightError(f"MLflow cannot use the database {path}: {_one_line(exc)}") from None


def _check_http(uri: str, timeout_s: float) -> None:
    """Health, an experiments search, and a write, each one request with ``timeout_s`` and no retries."""
    parts = urlsplit(uri)
    if not parts.hostname:
        raise PreflightError(f"tracking URI {uri!r} names no host; use http://HOST:PORT")
    response = _http(uri, "/health", "GET", timeout_s)
    if response.status_code != 200:
        raise PreflightError(f"{uri} is not an MLflow tracking server: GET /health answered HTTP "
                             f"{response.status_code} (is the URI the one `mlflow server` prints?)")
    _mlflow_call(uri, "experiments/search", "POST", timeout_s, json={"max_results": 1}, doing="search experiments")
    experiment = _probe_experiment(uri, timeout_s)
    _mlflow_call(uri, "experiments/set-experiment-tag", "POST", timeout_s, doing="accept a write",
                 json={"experiment_id": experiment, "key": PROBE_TAG,
                       "value": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")})


def _probe_experiment(uri: str, timeout_s: float) -> str:
    """The id of the active ``study-preflight`` experiment, created (or restored) if needed."""
    found = _mlflow_call(uri, "experiments/get-by-name", "GET", timeout_s, doing="read an experiment",
                         params={"experiment_name": PROBE_EXPERIMENT}, missing_ok=True)
    if found is None:
        created = _mlflow_call(uri, "experiments/create", "POST", timeout_s, doing="accept a write",
                               json={"name": PROBE_EXPERIMENT}, exists_ok=True)
        if created is not None:
            return str(created["experiment_id"])
        # Another check created it meanwhile.
        found = _mlflow_call(uri, "experiments/get-by-name", "GET", timeout_s, doing="read an experiment",
                             params={"experiment_name": PROBE_EXPERIMENT})
    experiment = found["experiment"]
    if experiment.get("lifecycle_stage") == "deleted":
        _mlflow_call(uri, "experiments/restore", "POST", timeout_s, doing="accept a write",
                     json={"experiment_id": experiment["experiment_id"]})
    return str(experiment["experiment_id"])


def _mlflow_call(uri: str, endpoint: str, method: str, timeout_s: float, doing: str,
                 missing_ok: bool = False, exists_ok: bool = False, **kwargs: Any) -> dict[str, Any] | None:
    """One MLflow REST call (``/api/2.0/mlflow/ENDPOINT``); its JSON, None for a tolerated error."""
    response = _http(uri, f"/api/2.0/mlflow/{endpoint}", method, timeout_s, **kwargs)
    if response.status_code == 200:
        try:
            return response.json()
        except ValueError:
            raise PreflightError(f"{uri} answered {endpoint} with something other than JSON; "
                                 f"is it an MLflow tracking server?") from None
    try:
        error = response.json()
    except ValueError:
        error = {}
    code = error.get("error_code", "") if isinstance(error, dict) else ""
    if missing_ok and code == "RESOURCE_DOES_NOT_EXIST":
        return None
    if exists_ok and code == "RESOURCE_ALREADY_EXISTS":
        return None
    if response.status_code in (401, 403):
        raise PreflightError(f"the MLflow server {uri} refused to {doing} (HTTP {response.status_code}): set "
                             f"MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD, or MLFLOW_TRACKING_TOKEN, "
                             f"to an account that may create experiments and runs")
    message = error.get("message", "") if isinstance(error, dict) else ""
    detail = _one_line(message or response.text or response.reason or "no details")[:300]
    raise PreflightError(f"the MLflow server {uri} did not {doing} (HTTP {response.status_code}"
                         f"{', ' + code if code else ''}): {detail}")


def _http(uri: str, endpoint: str, method: str, timeout_s: float, **kwargs: Any) -> Any:
    """One request through MLflow's HTTP helper (its credentials and TLS settings), without retries."""
    import requests
    from mlflow.utils.credentials import get_default_host_creds
    from mlflow.utils.rest_utils import http_request

    try:
        return http_request(get_default_host_creds(uri), endpoint, method, max_retries=0, backoff_factor=0,
                            timeout=timeout_s, raise_on_status=False, retry_read_errors=False,
                            respect_retry_after_header=False, retry_on_retry_after=False, **kwargs)
    except Exception as exc:  # noqa: BLE001 - MLflow wraps requests' errors; classify by the cause
        cause = _requests_cause(exc)
        where = f"the MLflow server {uri}"
        if isinstance(cause, requests.exceptions.ConnectTimeout):
            raise PreflightError(f"no answer from {where} within {timeout_s:g} s (connect timeout: is the host "
                                 f"right and reachable from here, or does a firewall drop the traffic?)") from None
        if isinstance(cause, requests.exceptions.ReadTimeout):
            raise PreflightError(f"{where} accepted the connection but did not answer {endpoint} within "
                                 f"{timeout_s:g} s") from None
        if isinstance(cause, requests.exceptions.SSLError):
            raise PreflightError(f"TLS failed with {where}: {_one_line(cause)[:200]} (MLFLOW_TRACKING_SERVER_CERT_PATH "
                                 f"names a CA bundle; MLFLOW_TRACKING_INSECURE_TLS=true skips the check)") from None
        if isinstance(cause, requests.exceptions.ConnectionError):
            reason = "connection refused" if _refused(cause) else _one_line(cause)[:200]
            raise PreflightError(f"cannot connect to {where}: {reason} (is `mlflow server` running there, "
                                 f"on that port?)") from None
        raise PreflightError(f"request to {where} failed: {_one_line(exc)[:300]}") from None


def _requests_cause(exc: BaseException) -> BaseException:
    """The first ``requests`` exception in the cause/context chain of ``exc`` (else ``exc``)."""
    import requests

    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, requests.exceptions.RequestException):
            return current
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return exc


def _refused(exc: BaseException) -> bool:
    seen: set[int] = set()
    current: Any = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, ConnectionRefusedError) or "Connection refused" in str(current):
            return True
        seen.add(id(current))
        current = getattr(current, "reason", None) or current.__cause__ or current.__context__
    return False


# ------------------------------------------------------------------------------------------- storage
def is_uri(storage: str) -> bool:
    """True for a storage URI such as ``s3://bucket/path`` (anything with ``scheme://``)."""
    return "://" in storage


def check_storage_path(storage: str) -> None:
    """Raise PreflightError unless the local Tune storage folder ``storage`` exists (or is created) and
    is writable: a probe file is written and removed in it.

    A URI (``s3://``, ``gs://``, any ``scheme://``) is not written to: that would need the cloud
    credentials Tune uses. It is resolved as Tune resolves it, with ``pyarrow.fs.FileSystem.from_uri``, so
    that an unknown scheme (``foo://``) or a URI pyarrow cannot resolve is a one-line PreflightError here
    instead of a traceback after Ray started. For ``s3://`` pyarrow asks AWS for the bucket's region (a
    network round trip; no region without network) unless the URI gives ``?region=...``.
    """
    if is_uri(storage):
        import pyarrow.fs

        try:
            pyarrow.fs.FileSystem.from_uri(storage)
        except Exception as exc:  # ArrowInvalid, OSError (region lookup, missing libhdfs), ...
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise PreflightError(f"--storage-path {storage}: pyarrow (which Tune uses) cannot resolve it: "
                                 f"{first}") from None
        return
    if not storage.strip():
        raise PreflightError("--storage-path is empty; give a folder (default ./ray_results) or a URI such as s3://...")
    _ensure_writable_folder(Path(storage).expanduser().absolute(), "Tune's storage (--storage-path)")


# ----------------------------------------------------------------------------------------------- env
def check_env_id(env_id: str) -> None:
    """Raise PreflightError unless ``env_id`` is registered in gymnasium; the message names the closest ids.

    Only the registry is read (``gymnasium.spec``): importing gymnasium registers every id by its entry
    point string, without importing MuJoCo or Box2D, so this takes about a quarter of a second.
    """
    import gymnasium as gym

    if not isinstance(env_id, str) or not env_id:
        raise PreflightError(f"env_id must be a gymnasium environment id such as 'CartPole-v1', got {env_id!r}")
    if ":" in env_id:  # "module:Id": gymnasium.make imports the module, which registers Id
        module, env_id = env_id.split(":", 1)
        import_env_module(module, "env_id")
    try:
        gym.spec(env_id)
        return
    except gym.error.Error:
        pass
    ids = sorted(gym.registry)
    by_lower = {i.lower(): i for i in ids}
    close = [by_lower[c] for c in difflib.get_close_matches(env_id.lower(), list(by_lower), n=3, cutoff=0.6)]
    hint = (f"; closest registered: {', '.join(close)}" if close
            else "; `python -c \"import gymnasium; print(sorted(gymnasium.registry))\"` lists the registered ids")
    raise PreflightError(f"env_id '{env_id}' is not a registered gymnasium environment{hint}")


def check_env(env_id: str, env_kwargs: dict[str, Any] | None = None, env_module: str | None = None) -> None:
    """Raise PreflightError unless ``env_id`` (after importing ``env_module``) is registered, gymnasium makes
    it with ``env_kwargs``, and its observation and action spaces are ones the learners support
    (``trainables.envs.SUPPORTED_SPACES``): one environment is made and closed here, before Ray
    starts, so that a bad environment is one line in seconds instead of a failure in every trial."""
    from trainables.envs import SUPPORTED_SPACES, make_env, space_problem

    if env_module:
        import_env_module(env_module, "env_module")
    check_env_id(env_id)
    shown = f" with env_kwargs {env_kwargs}" if env_kwargs else ""
    try:
        env = make_env(env_id, env_kwargs, env_module)
    except TypeError as exc:
        raise PreflightError(f"env_kwargs: gymnasium.make('{env_id}'){shown} failed: {_one_line(exc)}") from None
    except Exception as exc:  # noqa: BLE001 - a missing extra (box2d), a constructor's own error
        raise PreflightError(f"cannot make '{env_id}'{shown}: {_one_line(exc)}") from None
    try:
        problem = space_problem(env.observation_space, env.action_space)
    finally:
        env.close()
    if problem is not None:
        raise PreflightError(f"{env_id}: {problem}, which the learners do not support; supported: {SUPPORTED_SPACES}")


def import_env_module(module: str, key: str) -> None:
    """Import the module that registers a user's environment (``module:Id`` env ids, ``env_module``);
    PreflightError with the module's own error when it cannot be imported."""
    from trainables.envs import load_env_module

    try:
        load_env_module(module)
    except ImportError as exc:
        raise PreflightError(f"{key}: cannot import the module '{module}': {exc} (it must be importable here "
                             f"and in every Ray worker: on PYTHONPATH, or a .py file next to the study file)") from None
    except Exception as exc:  # noqa: BLE001 - the user's module: report its error, not ours
        raise PreflightError(f"{key}: importing '{module}' raised {type(exc).__name__}: {_one_line(exc)}") from None


# ------------------------------------------------------------------------------------------ experiment
STORAGE_TAG = "study.storage"
"""Experiment tag: the Tune storage of the study that owns the experiment (absolute path or URI)."""


def claim_experiment(tracking_uri: str, name: str, storage: str, resume: bool, has_state: bool) -> None:
    """Raise PreflightError unless the MLflow experiment ``name`` is this study's; then mark it so.

    The experiment belongs to the storage in its ``study.storage`` tag. A study of the same name with
    another storage is another study (its own state, its own trials) and would write its stage runs
    into the same experiment and its report into the same ``reports/<name>/``: refused, naming the
    command that continues the owner. Two exceptions move the study: ``--resume`` with no study state on
    this storage (the state is rebuilt from MLflow, as after a lost or moved storage), and an experiment
    without the tag (made before the tag existed, or by hand), which this study claims. On a sqlite store
    the check and the claim hold the store's lock file, so two studies started together cannot both claim
    a new experiment; an MLflow server has no such lock (two starts within a second can both pass).
    """
    from mlflow.tracking import MlflowClient

    scheme = urlsplit(tracking_uri).scheme.lower()
    lock = sqlite_schema_lock(sqlite_path(tracking_uri)) if scheme == "sqlite" else contextlib.nullcontext()
    with lock:
        client = MlflowClient(tracking_uri)
        try:
            experiment = client.get_experiment_by_name(name)
            owner = experiment.tags.get(STORAGE_TAG) if experiment is not None else None
            if owner is not None and owner != storage and not (resume and not has_state):
                raise PreflightError(
                    f"study '{name}' already has the MLflow experiment '{name}' at {tracking_uri}, run with the "
                    f"Tune storage {owner}, not this run's {storage}: two studies of one name would mix their runs "
                    f"and reports; continue that one with: {_start_command(owner, name)}, or give this one "
                    f"another --name")
            if experiment is None:
                from study.tracking import get_or_create_experiment

                experiment_id = get_or_create_experiment(client, name)
            else:
                experiment_id = experiment.experiment_id
            if owner != storage:
                client.set_experiment_tag(experiment_id, STORAGE_TAG, storage)
        except PreflightError:
            raise
        except Exception as exc:  # noqa: BLE001 - the store failed: one line, before Ray
            raise PreflightError(f"MLflow at {tracking_uri}: cannot read or tag the experiment '{name}': "
                                 f"{_one_line(exc)}") from None


def _start_command(storage: str, name: str) -> str:
    """The owner's continue command from its record (study.run's started.json), else a generic one."""
    import shlex

    try:
        argv = json.loads((Path(storage) / name / "started.json").read_text())["argv"]
        return "python -m study.run " + shlex.join([*argv, "--resume"])
    except (OSError, ValueError, KeyError, TypeError):
        return f"python -m study.run FILE --name {name} --storage-path {storage} --resume"


# ----------------------------------------------------------------------------------------------- CLI
def positive_int(text: str) -> int:
    """argparse ``type=``: an integer >= 1 (e.g. ``--num-cpus``); else a usage error naming the value."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def _file_problem(path: Path) -> str | None:
    """Why ``path`` cannot be read as a study file, or None."""
    if path.is_dir():
        return f"'{path}' is a directory, not a search-space file (e.g. search_spaces/hopper.py)"
    if not path.exists():
        return f"no such file: '{path}'"
    if not path.is_file():
        return f"'{path}' is not a regular file"
    if not os.access(path, os.R_OK):
        return f"'{path}' cannot be read"
    return None


def existing_file(text: str) -> Path:
    """argparse ``type=``: a readable regular file; a directory is "is a directory", not "no such file"."""
    problem = _file_problem(Path(text))
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return Path(text)


# ---------------------------------------------------------------------------------------------- lock
LOCK_FILE = ".lock"
"""Name of the lock file in ``<storage>/<name>/``."""


@contextlib.contextmanager
def study_lock(storage: str, name: str) -> Iterator[Path | None]:
    """Hold an exclusive, non-blocking ``fcntl.flock`` on ``<storage>/<name>/.lock`` while the block runs.

    A second study with the same local storage folder and name (in this or another process) gets a
    PreflightError naming the holder: pid, host and start time, which the holder writes into the file.
    The lock is released on leaving the block, also on an exception. The kernel releases a flock when
    its holder dies, so a file left by a killed study does not block the next one; the pid in it is
    only for the message, never checked. The descriptor is not inherited by the processes the study
    starts (Python opens files non-inheritable, PEP 446), so Ray's processes cannot keep it locked.
    On NFS, Linux emulates flock with byte-range locks of the whole file, which all clients of the
    mount see (flock(2), since Linux 2.6.12).

    For a URI storage (``s3://``, ...), no lock is taken and the block gets None: there is no file to
    lock, and two studies there are not prevented from running at once.
    """
    if is_uri(storage):
        yield None
        return
    if not name or "/" in name or name in (".", "..") or "\x00" in name:
        raise PreflightError(f"study name {name!r} cannot name a folder; use letters, digits, - and _")
    folder = Path(storage).expanduser().absolute() / name
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise PreflightError(f"cannot create the study lock {folder / LOCK_FILE}: {exc.strerror or exc}") from None
    lock_path = folder / LOCK_FILE
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise PreflightError(f"cannot lock {lock_path}: {exc.strerror or exc}") from None
            raise PreflightError(f"study '{name}' is already running with the storage {folder.parent} "
                                 f"({_holder_text(lock_path)}); wait for it to end, stop it, or use another "
                                 f"--storage-path") from None
        holder = {"pid": os.getpid(), "host": socket.gethostname(),
                  "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(holder) + "\n").encode(), 0)
        try:
            yield lock_path
        finally:
            os.ftruncate(fd, 0)  # an empty file: nobody holds it (a killed holder leaves its line behind)
    finally:
        os.close(fd)


def _holder_text(lock_path: Path) -> str:
    """"pid 123 on host h, started ..." from the lock file; the holder writes it right after locking."""
    for _ in range(20):
        try:
            text = lock_path.read_text().strip()
        except OSError:
            text = ""
        if text:
            try:
                holder = json.loads(text)
                return f"pid {holder['pid']} on host {holder['host']}, started {holder['started']}"
            except (ValueError, KeyError, TypeError):
                return f"holder: {text[:200]}"
        time.sleep(0.05)  # locked a moment ago, not written yet
    return "holder unknown: the lock file is empty"
