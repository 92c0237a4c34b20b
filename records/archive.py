"""A study's results as a portable archive: Parquet tables and a JSON manifest, no MLflow schema in it.

    python -m records.archive export --experiment NAME --out DIR [--tracking-uri URI]
    python -m records.archive import DIR [--tracking-uri URI]

An archive folder holds:

- ``manifest.json``: the format name and schema version, the experiment (name, tags), every table's
  file, row count and SHA-256, every file's path, size and SHA-256, and a summary of the study: the
  stages with their plan fingerprint, status, waves and the tune stage's best settings per p (from each
  stage run's ``study_state/<stage>.json``), and the package versions the runs recorded.
- ``runs.parquet`` (run id, name, status, start and end time), ``params.parquet``, ``tags.parquet``
  (run id, key, value; the parent links are the runs' ``mlflow.parentRunId`` tags) and
  ``metrics.parquet`` (run id, key, step, value, timestamp: every point of every metric history).
- ``files/<run id>/<artifact path>``: every run's artifacts (the stage state, ``best_config.json``,
  Optuna's plots, the report's ``report.md``, ``summary.json`` and figures).

Only data: Parquet, JSON, Markdown, text and PNG files; nothing is unpickled or executed. An import
checks every table (columns, types, nulls, run ids, key and value limits, links between runs) and every
file (path inside the archive, allowed kind, size, SHA-256) before it writes anything; a bad archive is
refused with one ``error:`` line and the store is left as it was. An import is idempotent: each
imported run carries its source run id (tag ``archive.source_run_id``) and is marked complete
(``archive.complete``) last, so a second import adds nothing and an interrupted one is completed. An
export names an imported run by its source run id (without those two tags), so a study continued after
an import exports to an archive that imports again like the first.

``study.report --archive DIR`` reports from an archive's tables directly (:class:`ArchiveRunSource`, no
store: a whole study's archive in seconds). An import into a SQL store writes each run's rows as bulk
inserts in one transaction (:func:`write_run_data`): the Hopper-v5 archive's 1.06 M points took 81 s on
the loaded 2-core machine, 682 s with ``log_batch`` (docs/mlflow.md).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from records import names as N
from records.source import RunRecord, RunSource
from records.store import ensure_sqlite_store, quiet_store_logs, resolve_tracking_uri, search_all, tag_groups

FORMAT = "ppo-subsample-study-archive"
SCHEMA_VERSION = 1
"""Bumped whenever a table or the manifest changes; an archive of another version is refused."""
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one bar per file otherwise

MANIFEST = "manifest.json"
MANIFEST_LIMIT = 16 * 2**20
FILE_KINDS = (".json", ".md", ".txt", ".png", ".csv")
"""Artifacts an archive may hold: data only."""
TAG_SOURCE = "archive.source_run_id"
TAG_COMPLETE = "archive.complete"
PARENT = "mlflow.parentRunId"
RUN_STATUSES = ("RUNNING", "SCHEDULED", "FINISHED", "FAILED", "KILLED")
RUN_ID = re.compile(r"^[0-9a-f]{32}$")
KEY = re.compile(r"^[\w\-. /:]{1,250}$")
"""MLflow's characters for param, metric and tag keys (':' for MLflow's own tags)."""
MAX_PARAM, MAX_TAG, MAX_RUN_NAME = 6000, 8000, 250

TABLES: dict[str, tuple[tuple[str, str, bool], ...]] = {
    # column, pyarrow type, nullable
    "runs": (("run_id", "string", False), ("run_name", "string", True), ("status", "string", False),
             ("start_time", "int64", True), ("end_time", "int64", True)),
    "params": (("run_id", "string", False), ("key", "string", False), ("value", "string", False)),
    "tags": (("run_id", "string", False), ("key", "string", False), ("value", "string", False)),
    "metrics": (("run_id", "string", False), ("key", "string", False), ("step", "int64", False),
                ("value", "float64", False), ("timestamp", "int64", False)),
}


class ArchiveError(ValueError):
    """A bad archive or a bad request (the message is the one line printed)."""


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _schema(name: str) -> Any:
    import pyarrow as pa

    return pa.schema([pa.field(c, getattr(pa, t)(), nullable=n) for c, t, n in TABLES[name]])


# -- export -------------------------------------------------------------------------------------------

def _artifacts(client: Any, run_id: str, path: str | None = None) -> list[str]:
    out = []
    for info in client.list_artifacts(run_id, path):
        out += _artifacts(client, run_id, info.path) if info.is_dir else [info.path]
    return out


def export_archive(tracking_uri: str, experiment: str, out: Path) -> dict[str, Any]:
    """Write the experiment's archive to ``out`` (created; must be empty or absent); returns the manifest."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from mlflow.tracking import MlflowClient


    client = MlflowClient(tracking_uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None or exp.lifecycle_stage != "active":
        names = sorted(e.name for e in client.search_experiments())
        raise ArchiveError(f"no experiment '{experiment}' in {tracking_uri}; experiments there: "
                           + (", ".join(names) or "none"))
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise ArchiveError(f"{out} is not empty; give a new folder for the archive")
    (out / "files").mkdir(parents=True, exist_ok=True)
    runs = search_all(client, exp.experiment_id, order_by=["attributes.start_time ASC"])
    # A run imported from an archive is exported under its source run id, with the import's own tags left
    # out: an archive of a study continued after an import names its runs as the first archive did, so it
    # imports again (into a fresh store, or as nothing new into either store it came through). An import
    # cut short (no complete tag) is left out.
    partial = {r.info.run_id for r in runs if TAG_SOURCE in r.data.tags and r.data.tags.get(TAG_COMPLETE) != "true"}
    for run_id in sorted(partial):
        print(f"note: run {run_id}: an import cut short, left out", file=sys.stderr)
    runs = [r for r in runs if r.info.run_id not in partial]
    aid = {r.info.run_id: r.data.tags.get(TAG_SOURCE, r.info.run_id) for r in runs}
    rows: dict[str, list[dict[str, Any]]] = {name: [] for name in TABLES}
    files: list[dict[str, Any]] = []
    columns: dict[str, list[Any]] = {c: [] for c, _, _ in TABLES["metrics"]}  # columnar: millions of points
    for run in runs:
        store_id, run_id = run.info.run_id, aid[run.info.run_id]
        rows["runs"].append({"run_id": run_id, "run_name": run.info.run_name, "status": run.info.status,
                             "start_time": run.info.start_time, "end_time": run.info.end_time})
        rows["params"] += [{"run_id": run_id, "key": k, "value": v} for k, v in run.data.params.items()]
        rows["tags"] += [{"run_id": run_id, "key": k, "value": aid.get(v, v) if k == PARENT else v}
                         for k, v in run.data.tags.items() if k not in (TAG_SOURCE, TAG_COMPLETE)]
        for key in run.data.metrics:
            history = client.get_metric_history(store_id, key)
            columns["run_id"] += [run_id] * len(history)
            columns["key"] += [key] * len(history)
            columns["step"] += [int(m.step) for m in history]
            columns["value"] += [float(m.value) for m in history]
            columns["timestamp"] += [int(m.timestamp) for m in history]
        for artifact in _artifacts(client, store_id):
            if Path(artifact).suffix.lower() not in FILE_KINDS:
                print(f"note: run {store_id}: artifact {artifact} left out (not a data file)", file=sys.stderr)
                continue
            target = out / "files" / run_id / artifact
            target.parent.mkdir(parents=True, exist_ok=True)
            local = Path(client.download_artifacts(store_id, artifact, str(target.parent)))
            if local != target:  # MLflow puts a file at dst/<its base name>
                local.replace(target)
            files.append({"run_id": run_id, "path": artifact, "size": target.stat().st_size,
                          "sha256": _sha256(target)})
    tables = {}
    for name, table_rows in rows.items():
        schema = _schema(name)
        table = (pa.Table.from_pydict(columns, schema=schema) if name == "metrics"
                 else pa.Table.from_pylist(table_rows, schema=schema))
        if name == "metrics":
            # Sorted per run and metric, ids and keys as dictionaries, steps and times as deltas: 20% smaller
            # than Parquet's defaults on the demo (the values themselves hardly compress).
            table = table.sort_by([("run_id", "ascending"), ("key", "ascending"), ("step", "ascending"),
                                   ("timestamp", "ascending")])
            pq.write_table(table, out / f"{name}.parquet", compression="zstd", compression_level=9,
                           use_dictionary=["run_id", "key"],
                           column_encoding={"step": "DELTA_BINARY_PACKED", "timestamp": "DELTA_BINARY_PACKED"})
        else:
            pq.write_table(table, out / f"{name}.parquet", compression="zstd", compression_level=9)
        tables[name] = {"file": f"{name}.parquet", "rows": table.num_rows, "sha256": _sha256(out / f"{name}.parquet")}
    manifest = {
        "format": FORMAT, "schema_version": SCHEMA_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "experiment": {"name": exp.name, "tags": dict(exp.tags)},
        "tables": tables, "files": files,
        "study": _study_summary(rows, out, files),
        "package_versions": _versions(rows["tags"]),
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1, allow_nan=False) + "\n")
    return manifest


def _study_summary(rows: Mapping[str, list[dict[str, Any]]], out: Path, files: Sequence[Mapping[str, Any]]) -> dict:
    """Per stage run: its stage, status, plan fingerprint and, from its study_state artifact, waves and
    choices; the number of seed runs per stage."""
    tags: dict[str, dict[str, str]] = {}
    for t in rows["tags"]:
        tags.setdefault(t["run_id"], {})[t["key"]] = t["value"]
    params: dict[str, dict[str, str]] = {}
    for p in rows["params"]:
        params.setdefault(p["run_id"], {})[p["key"]] = p["value"]
    status = {r["run_id"]: r["status"] for r in rows["runs"]}
    stages = []
    for run_id, run_tags in tags.items():
        if run_tags.get("role") != "stage":
            continue
        stage = run_tags.get("stage", "")
        entry: dict[str, Any] = {"run_id": run_id, "stage": stage, "status": status.get(run_id),
                                 "fingerprint": params.get(run_id, {}).get("fingerprint")}
        state_file = out / "files" / run_id / "study_state" / f"{stage}.json"
        if state_file.exists():
            state = json.loads(state_file.read_text())
            entry.update(state_status=state.get("status"),
                         waves=[{"trials": w.get("trials"), "status": w.get("status")} for w in state.get("waves", [])],
                         best_per_p=state.get("result", {}).get("best_per_p"))
        entry["seed_runs"] = sum(1 for t in tags.values() if t.get("role") == "trial" and t.get(PARENT) == run_id)
        stages.append(entry)
    return {"stages": stages, "best_config": [f["run_id"] + "/" + f["path"] for f in files
                                              if f["path"].endswith("best_config.json")],
            "reports": [f["run_id"] + "/" + f["path"] for f in files if f["path"].endswith(("report.md", "summary.json"))]}


def _versions(tag_rows: Sequence[Mapping[str, str]]) -> dict[str, Any]:
    from importlib import metadata

    recorded: dict[str, set[str]] = {}
    for t in tag_rows:
        if t["key"].startswith("repro.version."):
            recorded.setdefault(t["key"][len("repro.version."):], set()).add(t["value"])
    exporter = {}
    for package in ("mlflow", "pyarrow"):
        try:
            exporter[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            pass
    return {"recorded_by_runs": {k: sorted(v) for k, v in sorted(recorded.items())}, "exporter": exporter}


# -- validation ---------------------------------------------------------------------------------------

def _fail(archive: Path, what: str) -> ArchiveError:
    return ArchiveError(f"{archive}: {what}; nothing was imported")


def read_archive(archive: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """The manifest and every table of an archive, each checked (the metrics as a pyarrow Table, the others
    as rows); raises ArchiveError naming what is wrong."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    archive = Path(archive)
    path = archive / MANIFEST
    if not archive.is_dir():
        raise ArchiveError(f"{archive}: no such archive folder")
    if not path.is_file():
        raise _fail(archive, f"no {MANIFEST} (not a study archive)")
    if path.stat().st_size > MANIFEST_LIMIT:
        raise _fail(archive, f"{MANIFEST} is larger than {MANIFEST_LIMIT} bytes")
    try:
        manifest = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise _fail(archive, f"{MANIFEST} is not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise _fail(archive, f"{MANIFEST} is not a {FORMAT} manifest")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        older = isinstance(version, int) and version < SCHEMA_VERSION
        raise _fail(archive, f"schema version {version!r} is {'older than' if older else 'not'} the version this "
                             f"code reads ({SCHEMA_VERSION}); "
                             + ("export the study again from its MLflow store with this version"
                                if older else "use the version of this project that wrote it"))
    experiment = manifest.get("experiment")
    if not (isinstance(experiment, dict) and isinstance(experiment.get("name"), str)
            and 0 < len(experiment["name"]) <= 500 and isinstance(experiment.get("tags", {}), dict)
            and all(isinstance(k, str) and isinstance(v, str) for k, v in experiment.get("tags", {}).items())):
        raise _fail(archive, "manifest 'experiment' must hold a name (text, 1-500 characters) and text tags")
    tables_entry = manifest.get("tables")
    if not isinstance(tables_entry, dict) or set(tables_entry) != set(TABLES):
        raise _fail(archive, f"manifest 'tables' must name exactly {', '.join(TABLES)}")
    tables: dict[str, Any] = {}
    for name in TABLES:
        entry = tables_entry[name]
        file = archive / f"{name}.parquet"
        if not isinstance(entry, dict) or entry.get("file") != f"{name}.parquet":
            raise _fail(archive, f"manifest table '{name}' must be the file {name}.parquet")
        if not file.is_file():
            raise _fail(archive, f"{name}.parquet is missing")
        if _sha256(file) != entry.get("sha256"):
            raise _fail(archive, f"{name}.parquet does not match its SHA-256 in the manifest (changed or truncated)")
        try:
            table = pq.read_table(file)
        except (pa.ArrowException, OSError) as exc:
            raise _fail(archive, f"{name}.parquet is not a readable Parquet file ({exc})") from None
        expected = _schema(name)
        if table.schema.remove_metadata() != expected and not table.schema.remove_metadata().equals(expected):
            got = ", ".join(f"{f.name}: {f.type}" for f in table.schema)
            want = ", ".join(f"{c}: {t}" for c, t, _ in TABLES[name])
            raise _fail(archive, f"{name}.parquet has columns ({got}); expected ({want})")
        if table.num_rows != entry.get("rows"):
            raise _fail(archive, f"{name}.parquet has {table.num_rows} rows, the manifest says {entry.get('rows')!r}")
        for column, _, nullable in TABLES[name]:
            if not nullable and table.column(column).null_count:
                raise _fail(archive, f"{name}.parquet: column '{column}' has empty values")
        # The metrics (millions of points for a large study) stay columnar; the others become rows.
        tables[name] = table if name == "metrics" else table.to_pylist()
    _check_rows(archive, tables)
    _check_files(archive, manifest.get("files"), {r["run_id"] for r in tables["runs"]})
    return manifest, tables


def _check_rows(archive: Path, tables: Mapping[str, Any]) -> None:
    run_ids = set()
    for row in tables["runs"]:
        if not RUN_ID.match(row["run_id"]):
            raise _fail(archive, f"runs.parquet: run id {row['run_id']!r} is not 32 hex digits")
        if row["run_id"] in run_ids:
            raise _fail(archive, f"runs.parquet: run {row['run_id']} appears twice")
        run_ids.add(row["run_id"])
        if row["status"] not in RUN_STATUSES:
            raise _fail(archive, f"runs.parquet: run {row['run_id']} has status {row['status']!r}; "
                                 f"allowed: {', '.join(RUN_STATUSES)}")
        if row["run_name"] is not None and len(row["run_name"]) > MAX_RUN_NAME:
            raise _fail(archive, f"runs.parquet: run {row['run_id']}'s name is longer than {MAX_RUN_NAME} characters")
        for key in ("start_time", "end_time"):
            if row[key] is not None and not 0 <= row[key] < 10**14:
                raise _fail(archive, f"runs.parquet: run {row['run_id']} has {key} {row[key]}")
    import pyarrow.compute as pc

    metrics = tables["metrics"]
    for run_id in pc.unique(metrics["run_id"]).to_pylist():
        if run_id not in run_ids:
            raise _fail(archive, f"metrics.parquet: run id {run_id!r} is not in runs.parquet")
    for key in pc.unique(metrics["key"]).to_pylist():
        if not KEY.match(key):
            raise _fail(archive, f"metrics.parquet: key {key[:80]!r} is not a valid MLflow key (letters, digits, "
                                 "_ - . / : and spaces, 1-250 characters)")
    if metrics.num_rows and (pc.min(metrics["timestamp"]).as_py() < 0 or pc.max(metrics["timestamp"]).as_py() >= 10**14):
        raise _fail(archive, "metrics.parquet: a timestamp is out of range")
    limits = {"params": MAX_PARAM, "tags": MAX_TAG}
    for name in ("params", "tags"):
        seen: set[tuple[Any, ...]] = set()
        for row in tables[name]:
            if row["run_id"] not in run_ids:
                raise _fail(archive, f"{name}.parquet: run id {row['run_id']!r} is not in runs.parquet")
            if not KEY.match(row["key"]):
                raise _fail(archive, f"{name}.parquet: key {row['key'][:80]!r} of run {row['run_id']} is not a valid "
                                     "MLflow key (letters, digits, _ - . / : and spaces, 1-250 characters)")
            if name in limits and len(row["value"]) > limits[name]:
                raise _fail(archive, f"{name}.parquet: value of '{row['key']}' of run {row['run_id']} is longer "
                                     f"than {limits[name]} characters")
            ident = (row["run_id"], row["key"])
            if ident in seen:
                raise _fail(archive, f"{name}.parquet: '{row['key']}' of run {row['run_id']} appears twice")
            seen.add(ident)
    for row in tables["tags"]:
        if row["key"] == PARENT and row["value"] not in run_ids:
            raise _fail(archive, f"tags.parquet: run {row['run_id']}'s parent {row['value']!r} is not in runs.parquet")
        if row["key"] in (TAG_SOURCE, TAG_COMPLETE):
            raise _fail(archive, f"tags.parquet: run {row['run_id']} carries the import tag '{row['key']}'")


def _check_files(archive: Path, files: Any, run_ids: set[str]) -> None:
    if not isinstance(files, list):
        raise _fail(archive, "manifest 'files' must be a list")
    listed = set()
    root = (archive / "files").resolve()
    for entry in files:
        if not (isinstance(entry, dict) and isinstance(entry.get("run_id"), str) and isinstance(entry.get("path"), str)
                and isinstance(entry.get("size"), int) and isinstance(entry.get("sha256"), str)):
            raise _fail(archive, "manifest 'files' entries must hold run_id, path, size and sha256")
        if entry["run_id"] not in run_ids:
            raise _fail(archive, f"file {entry['path']!r} belongs to run {entry['run_id']!r}, which is not in runs.parquet")
        relative = Path(entry["path"])
        if relative.is_absolute() or ".." in relative.parts or not relative.parts:
            raise _fail(archive, f"file path {entry['path']!r} leaves the archive")
        if relative.suffix.lower() not in FILE_KINDS:
            raise _fail(archive, f"file {entry['path']!r} is not one of the data kinds {', '.join(FILE_KINDS)}")
        path = (archive / "files" / entry["run_id"] / relative)
        if not path.resolve().is_relative_to(root) or path.is_symlink():
            raise _fail(archive, f"file path {entry['path']!r} leaves the archive")
        if not path.is_file():
            raise _fail(archive, f"file files/{entry['run_id']}/{entry['path']} is missing")
        if path.stat().st_size != entry["size"] or _sha256(path) != entry["sha256"]:
            raise _fail(archive, f"file files/{entry['run_id']}/{entry['path']} does not match the manifest "
                                 "(changed or truncated)")
        listed.add(path.resolve())
    if (archive / "files").exists():
        for path in (archive / "files").rglob("*"):
            if path.is_symlink() or (path.is_file() and path.resolve() not in listed):
                raise _fail(archive, f"{path.relative_to(archive)} is not listed in the manifest")


# -- import -------------------------------------------------------------------------------------------

def import_archive(archive: Path, tracking_uri: str) -> dict[str, int]:
    """Load an archive into the store; returns counts (runs imported, skipped as already there).

    Everything is checked first (:func:`read_archive`); then the experiment is created if needed and the
    runs are written parents first. A run already imported (or the original run itself, in the store
    the archive came from) is skipped; one whose import was cut short is replaced."""
    from mlflow.tracking import MlflowClient

    archive = Path(archive)
    manifest, tables = read_archive(archive)
    ensure_sqlite_store(tracking_uri)  # a new store from the cached empty schema, not MLflow's migrations
    client = MlflowClient(tracking_uri)
    name = manifest["experiment"]["name"]
    exp = client.get_experiment_by_name(name)
    if exp is None:
        experiment_id = client.create_experiment(name, tags=manifest["experiment"]["tags"])
    else:
        experiment_id = exp.experiment_id
        if exp.lifecycle_stage == "deleted":
            client.restore_experiment(experiment_id)
        for key, value in manifest["experiment"]["tags"].items():
            if exp.tags.get(key) is None:
                client.set_experiment_tag(experiment_id, key, value)
    existing: dict[str, str] = {}
    partial: list[str] = []
    for run in search_all(client, experiment_id):
        source = run.data.tags.get(TAG_SOURCE)
        if source is None:
            existing[run.info.run_id] = run.info.run_id  # an original run (the store the archive came from)
        elif run.data.tags.get(TAG_COMPLETE) == "true":
            existing[source] = run.info.run_id
        else:
            partial.append(run.info.run_id)
    for run_id in partial:
        client.delete_run(run_id)
    by_run: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for table in ("params", "tags"):
        for row in tables[table]:
            by_run.setdefault(row["run_id"], {}).setdefault(table, []).append(row)
    points = _points_by_run(tables["metrics"])
    spans = points.pop("spans")
    parents = {r["run_id"]: r["value"] for r in tables["tags"] if r["key"] == PARENT}

    def depth(run_id: str) -> int:
        seen = 0
        while run_id in parents and seen < len(parents) + 1:
            run_id, seen = parents[run_id], seen + 1
        return seen

    files: dict[str, list[str]] = {}
    for entry in manifest["files"]:
        files.setdefault(entry["run_id"], []).append(entry["path"])
    imported = skipped = 0
    for row in sorted(tables["runs"], key=lambda r: (depth(r["run_id"]), r["start_time"] or 0)):
        source = row["run_id"]
        if source in existing:
            skipped += 1
            continue
        data = by_run.get(source, {})
        tags = {t["key"]: t["value"] for t in data.get("tags", []) if t["key"] != "mlflow.runName"}
        if PARENT in tags:
            tags[PARENT] = existing[tags[PARENT]]
        tags[TAG_SOURCE] = source
        run = client.create_run(experiment_id, start_time=row["start_time"], tags=tags, run_name=row["run_name"])
        run_id = run.info.run_id
        for path in files.get(source, []):
            parent = str(Path(path).parent)
            client.log_artifact(run_id, str(archive / "files" / source / path), None if parent == "." else parent)
        # Params, every metric point and last the complete tag (one transaction on a SQL store).
        start, stop = spans.get(source, (0, 0))
        write_run_data(client, run_id, data.get("params", []), points["key"][start:stop],
                       *(points[c][start:stop] for c in ("value", "timestamp", "step")), tags={TAG_COMPLETE: "true"})
        if row["status"] != "RUNNING":
            client.set_terminated(run_id, row["status"], end_time=row["end_time"])
        existing[source] = run_id
        imported += 1
    # After the loop: seed runs of archives written before the group tag get it (records.store.tag_groups).
    tag_groups(client, experiment_id)
    return {"imported": imported, "skipped": skipped}


def _points_by_run(metrics: Any) -> dict[str, Any]:
    """The metrics table as columns grouped by run (a stable sort: each run's points keep the archive's
    order) and ``spans``: run id -> (start, stop) of its rows."""
    import pyarrow.compute as pc

    order = pc.sort_indices(metrics, sort_keys=[("run_id", "ascending")])
    table = metrics.take(order)
    run_ids = table["run_id"].to_pylist()
    spans: dict[str, tuple[int, int]] = {}
    for i, run_id in enumerate(run_ids):
        if run_id not in spans:
            spans[run_id] = (i, i)
    bounds = sorted(spans.values()) + [(len(run_ids), len(run_ids))]
    spans = {run_ids[a]: (a, b[0]) for (a, _), b in zip(bounds[:-1], bounds[1:])}
    return {"key": table["key"].to_pylist(), "value": table["value"].to_numpy(),
            "timestamp": table["timestamp"].to_numpy(), "step": table["step"].to_numpy(), "spans": spans}


def _sql_store(client: Any) -> Any:
    """The client's SQLAlchemy tracking store (sqlite, Postgres, MySQL), or None for any other store."""
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

    store = getattr(getattr(client, "_tracking_client", None), "store", None)
    return store if isinstance(store, SqlAlchemyStore) else None


_MAX_FLOAT = 1.7976931348623157e308
"""What MLflow's SQL store writes for +-inf (SQL has no infinity); NaN is written as 0 with is_nan set."""


def write_run_data(client: Any, run_id: str, params: Sequence[Mapping[str, str]], keys: Sequence[str],
                   values: Any, stamps: Any, steps: Any, tags: Mapping[str, str] | None = None) -> None:
    """An active run's params, metric points (parallel sequences of keys, values, timestamps in ms and
    steps) and last ``tags``: what ``log_batch`` and ``set_tag`` would write, for a run's whole history at
    once (the archive import; tests that build a store of synthetic runs).

    On a SQL store all of it goes in one transaction as bulk inserts (the metric history, each key's
    latest point, the params, the tags), without building an entity, a validation and an ORM object per
    point: the caller has checked keys, types and limits. Same rules as MLflow's store: NaN stored as 0
    with ``is_nan``, +-inf as +-max float, a point equal to an earlier one of the run (key, timestamp,
    step, value) written once, the latest point of a key the largest (step, timestamp, value), the first of
    equals. Other stores get ``log_batch`` (batches of 100 params and 1000 points, MLflow's limits) and
    ``set_tag``."""
    keys = list(keys)
    values, stamps, steps = (np.asarray(a, dtype=dt) for a, dt in ((values, float), (stamps, np.int64), (steps, np.int64)))
    tags = dict(tags or {})
    store = _sql_store(client)
    if store is None:
        from mlflow.entities import Metric, Param

        batch = [Param(p["key"], p["value"]) for p in params]
        for i in range(0, len(batch), 100):
            client.log_batch(run_id, params=batch[i:i + 100])
        metrics = [Metric(k, float(v), int(t), int(s)) for k, v, t, s in zip(keys, values, stamps, steps)]
        for i in range(0, len(metrics), 1000):
            client.log_batch(run_id, metrics=metrics[i:i + 1000])
        for key, value in tags.items():
            client.set_tag(run_id, key, value)
        return
    from sqlalchemy import insert
    from mlflow.store.tracking.dbmodels.models import SqlLatestMetric, SqlMetric, SqlParam, SqlTag

    nan = np.isnan(values)
    stored = np.where(nan, 0.0, np.clip(values, -_MAX_FLOAT, _MAX_FLOAT))
    rows: list[tuple[Any, ...]] = []
    seen: set[tuple[Any, ...]] = set()
    latest: dict[str, tuple[Any, ...]] = {}
    for key, value, stamp, step, is_nan in zip(keys, stored.tolist(), stamps.tolist(), steps.tolist(), nan.tolist()):
        ident = (key, stamp, step, value, is_nan)
        if ident in seen:
            continue
        seen.add(ident)
        rows.append(ident)
        best = latest.get(key)
        if best is None or (step, stamp, value) > (best[2], best[1], best[3]):
            latest[key] = ident
    columns = ("key", "timestamp", "step", "value", "is_nan")
    with store.ManagedSessionMaker(read_only=False) as session:
        store._check_run_is_active(store._get_run(run_uuid=run_id, session=session))
        connection = session.connection()
        for table, batch in ((SqlMetric.__table__, rows), (SqlLatestMetric.__table__, list(latest.values()))):
            if not batch:
                continue
            if connection.dialect.name == "sqlite":  # the driver's own executemany: no per-row binding in Python
                sql = (f"INSERT INTO {table.name} ({', '.join(columns)}, run_uuid) "
                       f"VALUES ({', '.join('?' * (len(columns) + 1))})")
                for i in range(0, len(batch), 50_000):
                    connection.exec_driver_sql(sql, [r + (run_id,) for r in batch[i:i + 50_000]])
            else:
                for i in range(0, len(batch), 20_000):
                    connection.execute(insert(table), [dict(zip(columns, r), run_uuid=run_id)
                                                       for r in batch[i:i + 20_000]])
        if params:
            connection.execute(insert(SqlParam.__table__), [{"key": p["key"], "value": p["value"], "run_uuid": run_id}
                                                            for p in params])
        if tags:
            connection.execute(insert(SqlTag.__table__), [{"key": k, "value": v, "run_uuid": run_id}
                                                          for k, v in tags.items()])


class ArchiveRunSource(RunSource):
    """An archive's runs read straight from its tables (no MLflow store): what ``study.report --archive``
    analyses. The same runs, tags, params and metric points, in the order they were exported, as the
    store the archive came from holds them."""

    def __init__(self, archive: Path) -> None:
        manifest, tables = read_archive(Path(archive))
        self.name = manifest["experiment"]["name"]
        tags: dict[str, dict[str, str]] = {}
        params: dict[str, dict[str, str]] = {}
        for table, into in (("tags", tags), ("params", params)):
            for row in tables[table]:
                into.setdefault(row["run_id"], {})[row["key"]] = row["value"]
        metrics = tables["metrics"]
        steps = metrics["step"].to_numpy().astype(float)
        values = metrics["value"].to_numpy(zero_copy_only=False).astype(float)
        self._points: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        if metrics.num_rows:
            # Group the points by (run, key) on integer codes (a CartPole archive's 1.2M points: 0.1 s,
            # where joining the two strings per point took 1.9 s); a stable sort keeps the exported order
            # within a (run, key).
            runs_coded = metrics["run_id"].combine_chunks().dictionary_encode()
            keys_coded = metrics["key"].combine_chunks().dictionary_encode()
            run_names, key_names = runs_coded.dictionary.to_pylist(), keys_coded.dictionary.to_pylist()
            run_codes = runs_coded.indices.to_numpy(zero_copy_only=False).astype(np.int64)
            key_codes = keys_coded.indices.to_numpy(zero_copy_only=False).astype(np.int64)
            codes = run_codes * len(key_names) + key_codes
            order = np.argsort(codes, kind="stable")
            sorted_codes = codes[order]
            starts = np.flatnonzero(np.r_[True, sorted_codes[1:] != sorted_codes[:-1]])
            for a, b in zip(starts, np.r_[starts[1:], len(order)]):
                idx = order[a:b]
                self._points[(run_names[run_codes[idx[0]]], key_names[key_codes[idx[0]]])] = (steps[idx], values[idx])
        logged: dict[str, set[str]] = {}
        for run_id, key in self._points:
            logged.setdefault(run_id, set()).add(key)
        self.runs = [RunRecord(r["run_id"], int(r["start_time"] or 0), tags.get(r["run_id"], {}),
                               params.get(r["run_id"], {}), frozenset(logged.get(r["run_id"], ())), r["status"])
                     for r in tables["runs"]]

    runs: list[RunRecord]
    """Every run of the archive."""

    def _with(self, role: str, parent: str | None = None) -> list[RunRecord]:
        return [r for r in self.runs if r.tags.get(N.TAG_ROLE) == role
                and r.tags.get(N.TAG_STAGE) == N.STAGE_THRESHOLD and (parent is None or r.tags.get(PARENT) == parent)]

    def stage_runs(self) -> list[RunRecord]:
        return self._with(N.ROLE_STAGE)

    def trial_runs(self, stage_run_id: str | None, limit: int | None = None) -> list[RunRecord]:
        found = self._with(N.ROLE_TRIAL, stage_run_id)
        return found[:limit] if limit else found

    def history(self, run_id: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
        return self._points.get((run_id, metric), (np.zeros(0), np.zeros(0)))


# -- command line -------------------------------------------------------------------------------------

def main(argv: Sequence[str] | None = None) -> int:
    from mlflow.exceptions import MlflowException

    parser = argparse.ArgumentParser(prog="python -m records.archive", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    export = commands.add_parser("export", help="write a study's archive")
    export.add_argument("--experiment", required=True, help="the study's MLflow experiment (its name)")
    export.add_argument("--out", type=Path, required=True, help="a new folder for the archive")
    export.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, "
                                                             "else sqlite:///mlflow.db)")
    load = commands.add_parser("import", help="load an archive into an MLflow store")
    load.add_argument("archive", type=Path, help="the archive folder")
    load.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, "
                                                           "else sqlite:///mlflow.db)")
    args = parser.parse_args(argv)
    uri = resolve_tracking_uri(args.tracking_uri)
    quiet_store_logs()
    started = time.monotonic()
    try:
        if args.command == "export":
            manifest = export_archive(uri, args.experiment, args.out)
            size = sum(p.stat().st_size for p in args.out.rglob("*") if p.is_file())
            print(f"archive of '{args.experiment}': {args.out} ({len(manifest['files'])} files, "
                  f"{manifest['tables']['runs']['rows']} runs, {manifest['tables']['metrics']['rows']} metric points, "
                  f"{size / 2**20:.2f} MiB) in {time.monotonic() - started:.1f} s")
        else:
            counts = import_archive(args.archive, uri)
            print(f"imported {args.archive} into {uri}: {counts['imported']} runs added, {counts['skipped']} already "
                  f"there, in {time.monotonic() - started:.1f} s")
    except ArchiveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except MlflowException as exc:
        print(f"error: MLflow at {uri}: {exc.message}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
