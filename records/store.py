"""The MLflow side of a study's record: the tracking-URI rule, the queries of the layout in
:mod:`records.names` (paged search, the filters of stage and seed runs, metric histories) and the analysis
run the report writes. Every command that reads or writes a study's store goes through these, so one
rule names the store and one set of filters finds its runs; the study's own writes (stage runs, seed
runs, reconciliation) are in ``study.tracking``."""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from mlflow.entities import Experiment, Metric, Param, Run
from mlflow.tracking import MlflowClient

from records import names as N


def resolve_tracking_uri(uri: str | None) -> str:
    """The one tracking-URI rule of every command: ``--tracking-uri``, else ``$MLFLOW_TRACKING_URI``,
    else ``sqlite:///mlflow.db`` in the working directory; a relative sqlite path made absolute, so that
    every printout names one file."""
    uri = uri or os.environ.get("MLFLOW_TRACKING_URI") or N.DEFAULT_TRACKING_URI
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri[len(prefix):].startswith("/"):
        return prefix + str(Path(uri[len(prefix):]).resolve())
    return uri


def search_all(client: MlflowClient, experiment_id: str, filter_string: str = "",
               max_results: int | None = None, order_by: list[str] | None = None) -> list[Run]:
    """Every run of the experiment matching the filter (search_runs is paged)."""
    runs: list[Run] = []
    token: str | None = None
    while True:
        page = client.search_runs([experiment_id], filter_string=filter_string,
                                  max_results=max_results or 1000, page_token=token, order_by=order_by)
        runs.extend(page)
        token = page.token
        if not token or (max_results is not None and len(runs) >= max_results):
            return runs


def seed_run_filter(parent_run_id: str, trial_id: str, seed: int) -> str:
    """The filter of one seed's run of a trial under a stage run (at most one run matches)."""
    return (f"tags.{N.TAG_PARENT} = '{parent_run_id}' and tags.{N.TAG_TRIAL_ID} = '{trial_id}' "
            f"and tags.{N.TAG_SEED} = '{seed}'")


def trial_filter(stage: str, parent_run_id: str | None = None) -> str:
    """The filter of a stage's seed runs (under one stage run, if given)."""
    text = f"tags.{N.TAG_ROLE} = '{N.ROLE_TRIAL}' and tags.{N.TAG_STAGE} = '{stage}'"
    return text + (f" and tags.{N.TAG_PARENT} = '{parent_run_id}'" if parent_run_id else "")


def experiments_with(client: MlflowClient, filter_string: str) -> tuple[list[Experiment], list[Experiment]]:
    """(every experiment, those holding at least one run matching the filter)."""
    experiments = client.search_experiments()
    return experiments, [e for e in experiments if search_all(client, e.experiment_id, filter_string, max_results=1)]


def metric_history(client: MlflowClient, run_id: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one metric of a run, as logged (float arrays; empty when never logged)."""
    points = client.get_metric_history(run_id, metric)
    return (np.array([m.step for m in points], dtype=float), np.array([m.value for m in points], dtype=float))


def log_analysis_run(client: MlflowClient, experiment_id: str, name: str, tags: Mapping[str, str],
                     metrics: Mapping[str, float], params: Mapping[str, Any], files: Sequence[Path]) -> str:
    """A finished run holding an analysis (tags, metrics at step 0, params, files as artifacts);
    marked FAILED and re-raised if logging fails halfway."""
    run = client.create_run(experiment_id, run_name=name, tags=dict(tags))
    try:
        timestamp = int(time.time() * 1000)
        client.log_batch(run.info.run_id, metrics=[Metric(k, float(v), timestamp, 0) for k, v in metrics.items()],
                         params=[Param(k, str(v)) for k, v in params.items()])
        for path in files:
            client.log_artifact(run.info.run_id, str(path))
    except BaseException:
        client.set_terminated(run.info.run_id, status="FAILED")
        raise
    client.set_terminated(run.info.run_id)
    return run.info.run_id


def delete_runs(client: MlflowClient, run_ids: Sequence[str]) -> None:
    """Soft-delete runs (MLflow keeps them in its trash until ``mlflow gc``)."""
    for run_id in run_ids:
        client.delete_run(run_id)


def ui_artifact_fragment(experiment_id: str, run_id: str, artifact: str) -> str:
    """``#/experiments/<id>/runs/<run id>/artifacts/<file>?workflowType=machine_learning``: where the MLflow
    UI opens one artifact of a run, relative to the UI's root (a PNG shown, a Markdown file rendered);
    ``study.ui.run_link`` puts a UI's address before it."""
    from urllib.parse import quote

    parts = artifact.strip("/").split("/")
    if not artifact.strip("/") or any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"artifact {artifact!r} is not a relative artifact path like 'report.md'")
    path = "/".join(quote(p, safe="") for p in parts)
    return f"#/experiments/{quote(experiment_id, safe='')}/runs/{quote(run_id, safe='')}/artifacts/{path}" \
           "?workflowType=machine_learning"


def tag_groups(client: MlflowClient, experiment_id: str) -> int:
    """Set the group tag (``records.names.TAG_GROUP``, :func:`records.names.group_name`) on every seed run
    of the experiment that has none: runs written before the tag existed (the committed archives).
    Returns how many runs were tagged."""
    from mlflow.entities import RunTag

    tagged = 0
    for run in search_all(client, experiment_id, f"tags.{N.TAG_ROLE} = '{N.ROLE_TRIAL}'"):
        tags = run.data.tags
        if N.TAG_GROUP in tags or N.TAG_P not in tags:
            continue
        group = N.group_name(tags[N.TAG_P], tags.get(N.TAG_METHOD, "subsample"))
        client.log_batch(run.info.run_id, tags=[RunTag(N.TAG_GROUP, group)])
        tagged += 1
    return tagged


def quiet_store_logs() -> None:
    """A command line's MLflow and alembic loggers at WARNING (no store-creation chatter on every run)."""
    import logging

    for name in ("mlflow", "alembic"):
        logging.getLogger(name).setLevel(logging.WARNING)


# -- a new sqlite store from a cached empty schema ---------------------------------------------------------

CACHE_ENV = "STUDY_CACHE_DIR"
"""Where the empty store is cached (default ``$XDG_CACHE_HOME/ppo-subsample-study``, else
``~/.cache/ppo-subsample-study``)."""


def _cache_dir() -> Path:
    given = os.environ.get(CACHE_ENV)
    if given:
        return Path(given).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "ppo-subsample-study"


def empty_store_template() -> Path | None:
    """A migrated, empty MLflow sqlite database for this MLflow version (no experiment in it), built once
    per cache folder and version; None where the cache folder cannot be written (then each new store is
    migrated by MLflow itself).

    MLflow builds a new sqlite store by running every alembic migration since its first schema: about 6
    CPU-seconds and several hundred committed transactions, each a disk flush. A copy of the result is the
    same schema at the same alembic head; MLflow's own check of the head runs when the copy is opened.
    Built in a temporary file and renamed into place, so a killed builder leaves no half-built template
    and two builders at once both end with a whole one."""
    import mlflow
    import sqlite3

    folder = _cache_dir()
    template = folder / f"mlflow-{mlflow.__version__}-empty.db"
    if template.is_file() and template.stat().st_size > 0:
        return template
    tmp = folder / f".{template.name}.{os.getpid()}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tmp.unlink(missing_ok=True)
        MlflowClient(f"sqlite:///{tmp}").search_experiments(max_results=1)  # MLflow migrates the new file
        with sqlite3.connect(tmp) as connection:  # its Default experiment: each copy makes its own on first open
            connection.execute("delete from experiment_tags")
            connection.execute("delete from experiments")
        connection.close()
        os.replace(tmp, template)
    except (OSError, sqlite3.Error):
        return None
    finally:  # a migration that failed part-way leaves no half-built file in the cache
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
    return template


def new_sqlite_store(path: Path) -> None:
    """Put an empty MLflow store at ``path`` (which does not exist yet): a copy of
    :func:`empty_store_template` when there is one, else MLflow's own migration. MLflow then opens it,
    checks its schema and adds the Default experiment as for any new store."""
    import shutil

    template = empty_store_template()
    if template is not None:
        shutil.copyfile(template, path)
    MlflowClient(f"sqlite:///{path}").search_experiments(max_results=1)


def ensure_sqlite_store(uri: str) -> None:
    """For a ``sqlite:///PATH`` URI whose file does not exist: :func:`new_sqlite_store` there (with its
    folder); any other URI, or a file that exists, is left to MLflow. Used where a command writes into a
    store it may be the first to use (the archive import; the study's preflight builds its own under a
    lock)."""
    try:
        path = sqlite_path(uri)
    except SqliteUriError:  # not a sqlite file: MLflow's to handle (or refuse)
        return
    if path.exists():
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    new_sqlite_store(path)


class SqliteUriError(ValueError):
    """A tracking URI that is not a sqlite file (another scheme, or an in-memory database)."""


def sqlite_path(uri: str) -> Path:
    """The database file of a ``sqlite:///relative.db`` or ``sqlite:////abs/path.db`` URI (query dropped),
    made absolute. SqliteUriError for another scheme and for an in-memory database (``sqlite://``,
    ``sqlite:///:memory:``), whose runs would vanish with the process."""
    prefix = "sqlite:///"
    if not uri.lower().startswith(prefix):
        if uri.lower().rstrip("/") == "sqlite:":
            raise SqliteUriError(f"tracking URI {uri!r} is an in-memory database; a study needs a file: "
                                 f"sqlite:///PATH/mlflow.db")
        raise SqliteUriError(f"tracking URI {uri!r} is not a sqlite file URI; use sqlite:///relative/mlflow.db "
                             f"or sqlite:////absolute/path/mlflow.db")
    raw = uri[len(prefix):].split("?", 1)[0]
    if raw in ("", ":memory:"):
        raise SqliteUriError(f"tracking URI {uri!r} is an in-memory database; a study needs a file: "
                             f"sqlite:///PATH/mlflow.db")
    return Path(raw).expanduser().absolute()
