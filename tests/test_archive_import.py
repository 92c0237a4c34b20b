"""The archive import's bulk path (records/archive.py, a SQL store) writes the store MLflow's own
``log_batch`` path writes: the same histories in the same order, the same latest values, params and tags,
on a small real sqlite store with the points that need care (NaN, +-inf, one step logged twice, a point
repeated in a crafted archive). tests/test_study_lifecycle.py checks an import of a whole study against
the store it came from."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from records import archive as A
from tests.study_helpers import new_store


@pytest.fixture(scope="module")
def empty_db(tmp_path_factory) -> Path:
    """An empty store with MLflow's schema (its migrations take seconds: made once, then copied)."""
    path = tmp_path_factory.mktemp("empty") / "empty.db"
    new_store(path)
    return path


def fresh(empty_db: Path, path: Path) -> str:
    shutil.copy(empty_db, path)
    return f"sqlite:///{path}"


def _store(tmp_path: Path, empty_db: Path) -> str:
    uri = fresh(empty_db, tmp_path / "source.db")
    client = MlflowClient(uri)
    exp = client.create_experiment("imp", tags={"study": "imp"})
    parent = client.create_run(exp, run_name="stage", tags={"role": "stage"})
    pid = parent.info.run_id
    client.log_batch(pid, params=[A_param("fingerprint", "abc"), A_param("p", "0.75")])
    (tmp_path / "state.json").write_text(json.dumps({"status": "finished"}))
    client.log_artifact(pid, str(tmp_path / "state.json"), "study_state")
    child = client.create_run(exp, run_name="seed 0", tags={"mlflow.parentRunId": pid, "role": "trial"})
    cid = child.info.run_id
    points = [Metric("loss", float(v), 1000 + s, s) for s, v in enumerate([3.0, 2.5, math.nan, 1.5])]
    points += [Metric("ret", math.inf, 5000, 0), Metric("ret", -math.inf, 5001, 1), Metric("ret", 7.0, 5002, 1)]
    points += [Metric("tie", 1.0, 9000, 2), Metric("tie", 2.0, 9000, 2), Metric("tie", 0.5, 8000, 3)]
    points += [Metric("long", float(i) * 0.5, 10_000 + i, i) for i in range(2500)]  # more than one batch
    for i in range(0, len(points), 1000):
        client.log_batch(cid, metrics=points[i:i + 1000])
    client.set_terminated(cid)
    client.set_terminated(pid, "FAILED")
    return uri


def A_param(key: str, value: str):  # noqa: N802
    from mlflow.entities import Param

    return Param(key, value)


def _view(uri: str) -> dict:
    """Everything a reader sees of each run, keyed by the source run id (the run's own for the source)."""
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("imp")
    runs = client.search_runs([exp.experiment_id])
    ids = {r.info.run_id: r.data.tags.get(A.TAG_SOURCE, r.info.run_id) for r in runs}
    out = {}
    for r in runs:
        tags = {k: ids.get(v, v) if k == A.PARENT else v for k, v in r.data.tags.items() if not k.startswith("archive.")}
        histories = {k: [(m.step, m.timestamp, m.value if not math.isnan(m.value) else "nan")
                         for m in client.get_metric_history(r.info.run_id, k)] for k in r.data.metrics}
        latest = {k: "nan" if math.isnan(v) else v for k, v in r.data.metrics.items()}
        out[ids[r.info.run_id]] = (r.info.run_name, r.info.status, r.info.start_time, r.info.end_time,
                                   r.data.params, tags, latest, histories,
                                   sorted(a.path for a in client.list_artifacts(r.info.run_id, "study_state")))
    return out


@pytest.fixture()
def archive(tmp_path: Path, empty_db: Path) -> tuple[str, Path]:
    uri = _store(tmp_path, empty_db)
    out = tmp_path / "archive"
    A.export_archive(uri, "imp", out)
    return uri, out


def test_the_bulk_import_writes_what_log_batch_writes(archive, tmp_path: Path, empty_db: Path, monkeypatch) -> None:
    source, folder = archive
    bulk = fresh(empty_db, tmp_path / "bulk.db")
    assert A.import_archive(folder, bulk) == {"imported": 2, "skipped": 0}
    with monkeypatch.context() as m:
        m.setattr(A, "_sql_store", lambda client: None)  # MLflow's own log_batch and set_tag path
        slow = fresh(empty_db, tmp_path / "slow.db")
        assert A.import_archive(folder, slow) == {"imported": 2, "skipped": 0}
    original, fast, reference = _view(source), _view(bulk), _view(slow)
    assert fast == reference == original
    child = next(v for v in fast.values() if v[0] == "seed 0")
    assert child[6]["ret"] == 7.0 and child[6]["tie"] == 0.5 and child[6]["loss"] == 1.5
    # MLflow's store writes +-inf as +-max float (SQL has no infinity); the bulk path does the same
    assert [p[2] for p in child[7]["ret"]][0] == 1.7976931348623157e308 and child[7]["ret"][-1][2] == 7.0
    assert len(child[7]["long"]) == 2500 and child[7]["loss"][2][2] == "nan"
    assert A.import_archive(folder, bulk) == {"imported": 0, "skipped": 2}  # idempotent


def test_a_repeated_point_in_a_crafted_archive_is_written_once_by_both_paths(archive, tmp_path: Path,
                                                                             empty_db: Path, monkeypatch) -> None:
    _, folder = archive
    table = pq.read_table(folder / "metrics.parquet")
    pq.write_table(pa.concat_tables([table, table.slice(0, 3)]), folder / "metrics.parquet")
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["tables"]["metrics"].update(rows=table.num_rows + 3, sha256=A._sha256(folder / "metrics.parquet"))
    (folder / "manifest.json").write_text(json.dumps(manifest))
    bulk, slow = fresh(empty_db, tmp_path / "b.db"), fresh(empty_db, tmp_path / "s.db")
    A.import_archive(folder, bulk)
    with monkeypatch.context() as m:
        m.setattr(A, "_sql_store", lambda client: None)
        A.import_archive(folder, slow)
    fast, reference = _view(bulk), _view(slow)
    assert fast == reference
    assert sum(len(h) for v in fast.values() for h in v[7].values()) == table.num_rows
