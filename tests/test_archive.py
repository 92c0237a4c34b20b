"""A study archive (python -m records.archive): export -> import into an empty store -> the same report;
a second import adds nothing; crafted, truncated and older-schema archives are refused before anything
is written. One tiny real study (Ray, Optuna, MLflow sqlite) serves every test of the file."""

from __future__ import annotations

import json
import shutil
import textwrap
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mlflow.tracking import MlflowClient

from records import archive as A
from records import names as N
from study.report import main as report_main
from tests.study_helpers import run_study

STUDY = """
STUDY = {
    "name": "arch",
    "env_id": "CartPole-v1",
    "seeds_per_trial": 3,
    "base": {"eval_interval": 1400, "eval_episodes": 1},
    "tune": {"space": {"subsample_fraction": {"choice": [1.0, 0.75]}, "update_epochs": {"choice": [1, 2]}},
             "num_samples": 2, "budget_steps": 2800, "scheduler": {"type": "none"}},
    "threshold": {"p_grid": [1.0, 0.75], "seeds": [0, 1, 2], "budget_steps": 4200},
}
"""


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished study's folder (mlflow.db, reports/) and its archive in ``<folder>/archive``."""
    folder = tmp_path_factory.mktemp("archived")
    path = folder / "arch_space.py"
    path.write_text(textwrap.dedent(STUDY))
    result = run_study(str(path), cwd=folder)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    code = A.main(["export", "--experiment", "arch", "--out", str(folder / "archive"),
                   "--tracking-uri", f"sqlite:///{folder / 'mlflow.db'}"])
    assert code == 0
    return folder


def all_runs(uri: str, name: str) -> list:
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(name)
    return [] if exp is None else client.search_runs([exp.experiment_id], max_results=1000)


def test_export_import_twice_and_report_from_the_archive(study: Path, tmp_path: Path, capsys) -> None:
    archive = study / "archive"
    manifest = json.loads((archive / "manifest.json").read_text())
    assert manifest["format"] == A.FORMAT and manifest["schema_version"] == A.SCHEMA_VERSION
    original = f"sqlite:///{study / 'mlflow.db'}"
    source = all_runs(original, "arch")
    assert manifest["tables"]["runs"]["rows"] == len(source) == 2 + 2 * 3 + 2 * 3 + 1  # stages, tune and threshold seed runs, analysis
    stages = {s["stage"]: s for s in manifest["study"]["stages"]}
    for run in source:
        if run.data.tags.get(N.TAG_ROLE) == N.ROLE_STAGE:
            entry = stages[run.data.tags[N.TAG_STAGE]]
            assert entry["fingerprint"] == run.data.params["fingerprint"] and entry["state_status"] == "finished"
    assert len(stages["threshold"]["waves"]) == 1 and stages["threshold"]["seed_runs"] == 6
    assert set(stages["tune"]["best_per_p"]) <= {"1", "0.75"} and stages["tune"]["best_per_p"]
    assert manifest["study"]["best_config"] and any(r.endswith("summary.json") for r in manifest["study"]["reports"])
    assert manifest["package_versions"]["recorded_by_runs"]["ray"]
    assert all(p.suffix in (".parquet", ".json", ".md", ".png") for p in archive.rglob("*") if p.is_file())

    target = f"sqlite:///{tmp_path / 'fresh.db'}"
    assert A.main(["import", str(archive), "--tracking-uri", target]) == 0
    assert A.main(["import", str(archive), "--tracking-uri", target]) == 0  # idempotent
    assert "0 runs added, 15 already there" in capsys.readouterr().out
    imported = all_runs(target, "arch")
    assert len(imported) == len(source)
    by_source = {r.data.tags[A.TAG_SOURCE]: r for r in imported}
    client, fresh = MlflowClient(original), MlflowClient(target)
    for run in source:
        copy = by_source[run.info.run_id]
        assert copy.info.run_name == run.info.run_name and copy.info.status == run.info.status
        assert copy.data.params == run.data.params
        assert {k: v for k, v in copy.data.tags.items() if not k.startswith("archive.")} == {
            k: v for k, v in run.data.tags.items() if k != N.TAG_PARENT} | (
            {N.TAG_PARENT: by_source[run.data.tags[N.TAG_PARENT]].info.run_id} if N.TAG_PARENT in run.data.tags else {})
        for key in run.data.metrics:
            assert ([(m.step, m.value) for m in fresh.get_metric_history(copy.info.run_id, key)]
                    == [(m.step, m.value) for m in client.get_metric_history(run.info.run_id, key)])
    # Importing into the store the archive came from adds nothing either.
    assert A.import_archive(archive, original) == {"imported": 0, "skipped": len(source)}

    # The study continued in the fresh store (one new run under an imported stage run), exported again: the
    # imported runs keep their source ids and lose the import's tags, so the second archive imports into a
    # new store, adds only the new run to the first store, and nothing to the store it came from.
    stage = next(r for r in imported if r.data.tags.get(N.TAG_ROLE) == N.ROLE_STAGE)
    new = fresh.create_run(stage.info.experiment_id, run_name="continued",
                           tags={N.TAG_PARENT: stage.info.run_id, "note": "after the import"})
    fresh.set_terminated(new.info.run_id)
    second = tmp_path / "second-archive"
    assert A.main(["export", "--experiment", "arch", "--out", str(second), "--tracking-uri", target]) == 0
    _, tables = A.read_archive(second)
    assert {r["run_id"] for r in tables["runs"]} == {r.info.run_id for r in source} | {new.info.run_id}
    assert not [t for t in tables["tags"] if t["key"].startswith("archive.")]
    parent = {t["run_id"]: t["value"] for t in tables["tags"] if t["key"] == N.TAG_PARENT}
    assert parent[new.info.run_id] == stage.data.tags[A.TAG_SOURCE]  # the stage run's id in the first store
    assert A.import_archive(second, target) == {"imported": 0, "skipped": len(source) + 1}
    assert A.import_archive(second, original) == {"imported": 1, "skipped": len(source)}
    added = next(r for r in all_runs(original, "arch") if r.info.run_name == "continued")
    assert added.data.tags[N.TAG_PARENT] == stage.data.tags[A.TAG_SOURCE]
    third = f"sqlite:///{tmp_path / 'third.db'}"
    assert A.import_archive(second, third) == {"imported": len(source) + 1, "skipped": 0}

    out = tmp_path / "report"
    assert report_main(["--archive", str(archive), "--out", str(out)]) == 0
    assert (json.loads((out / "summary.json").read_text())
            == json.loads((study / "reports" / "arch" / "summary.json").read_text()))


def rewrite_table(archive: Path, name: str, table: pa.Table) -> None:
    """Replace a table and update its manifest entry, as a crafted archive would."""
    pq.write_table(table, archive / f"{name}.parquet")
    manifest = json.loads((archive / "manifest.json").read_text())
    manifest["tables"][name].update(rows=table.num_rows, sha256=A._sha256(archive / f"{name}.parquet"))
    (archive / "manifest.json").write_text(json.dumps(manifest))


def test_bad_archives_are_refused_and_the_store_left_untouched(study: Path, tmp_path: Path, capsys) -> None:
    def copy(name: str) -> Path:
        target = tmp_path / name
        shutil.copytree(study / "archive", target)
        return target

    cases: list[tuple[Path, str]] = []
    truncated = copy("truncated")
    data = (truncated / "metrics.parquet").read_bytes()
    (truncated / "metrics.parquet").write_bytes(data[: len(data) // 2])
    cases.append((truncated, "metrics.parquet does not match its SHA-256"))

    older = copy("older")
    manifest = json.loads((older / "manifest.json").read_text())
    manifest["schema_version"] = 0
    (older / "manifest.json").write_text(json.dumps(manifest))
    cases.append((older, "schema version 0 is older than the version this code reads (1)"))

    orphan = copy("orphan")
    tags = pq.read_table(orphan / "tags.parquet").to_pylist()
    child = next(t for t in tags if t["key"] == N.TAG_PARENT)
    child["value"] = "f" * 32
    rewrite_table(orphan, "tags", pa.Table.from_pylist(tags, schema=A._schema("tags")))
    cases.append((orphan, f"parent '{'f' * 32}' is not in runs.parquet"))

    retyped = copy("retyped")
    metrics = pq.read_table(retyped / "metrics.parquet")
    rewrite_table(retyped, "metrics", metrics.set_column(3, "value", pa.array([str(v) for v in metrics["value"].to_pylist()])))
    cases.append((retyped, "metrics.parquet has columns"))

    escape = copy("escape")
    manifest = json.loads((escape / "manifest.json").read_text())
    manifest["files"][0]["path"] = "../../manifest.json"
    (escape / "manifest.json").write_text(json.dumps(manifest))
    cases.append((escape, "leaves the archive"))

    pickled = copy("pickled")
    run_id = pq.read_table(pickled / "runs.parquet")["run_id"][0].as_py()
    (pickled / "files" / run_id / "state.pkl").write_bytes(b"\x80\x04N.")
    manifest = json.loads((pickled / "manifest.json").read_text())
    manifest["files"].append({"run_id": run_id, "path": "state.pkl", "size": 4, "sha256": A._sha256(pickled / "files" / run_id / "state.pkl")})
    (pickled / "manifest.json").write_text(json.dumps(manifest))
    cases.append((pickled, "is not one of the data kinds"))

    target = f"sqlite:///{tmp_path / 'store.db'}"
    MlflowClient(target).create_experiment("other")
    before = [e.name for e in MlflowClient(target).search_experiments()]
    for folder, message in cases:
        assert A.main(["import", str(folder), "--tracking-uri", target]) == 2, folder.name
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and message in err, (folder.name, err)
        assert "nothing was imported" in err
        assert [e.name for e in MlflowClient(target).search_experiments()] == before  # untouched
    assert report_main(["--archive", str(older)]) == 2
    assert "schema version 0" in capsys.readouterr().err
