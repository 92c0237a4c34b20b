"""One tiny real study (Ray with two CPUs, Optuna, MLflow sqlite) taken through what a long study meets, and
shared by every test of the file: its driver killed the moment a tune trial ends and again the moment a
threshold trial ends (triggered by the event, not a time), an edited copy refused, resumed to the end with
Tune's storage, archived (``python -m records.archive``), the archive taken after the second kill imported
into a fresh store and resumed there from MLflow's record alone. Running the study once for all of it (it
used to be run once per file: kill events, recovery, archive, the edited-study refusal) is what keeps the
suite inside CI's room."""

from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
import textwrap
from dataclasses import dataclass
from pathlib import Path

import optuna
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mlflow.tracking import MlflowClient

from records import archive as A
from records import names as N
from study.report import main as report_main
from study.search import TUNE_TRIAL_ID
from tests.study_helpers import new_store, assert_complete_study, kill_at_event, run_study, study_command, study_env

BUDGET = 4200  # 3 CartPole updates per threshold seed
TUNE_BUDGET = 2800

STUDY = """
STUDY = {{
    "name": "life",
    "env_id": "CartPole-v1",
    "seeds_per_trial": 1,
    "base": {{"eval_interval": 1400, "eval_episodes": 1}},
    "tune": {{"space": {{"subsample_fraction": {{"choice": [1.0, 0.75]}}, "update_epochs": {{"choice": [1, 2]}}}},
             "num_samples": 3, "budget_steps": {tune_budget}, "scheduler": {{"type": "none"}}}},
    "threshold": {{"p_grid": {grid}, "seeds": [0, 1], "budget_steps": {budget}}},
}}
"""
TRIALS = {"threshold": 4, "tune": 3}
BUDGETS = {"threshold": BUDGET, "tune": TUNE_BUDGET}


def study_text(grid: str = "[1.0, 0.75]", budget: int = BUDGET) -> str:
    return textwrap.dedent(STUDY.format(grid=grid, budget=budget, tune_budget=TUNE_BUDGET))


def start(path: Path, cwd: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(study_command(str(path), *args), cwd=cwd, env=study_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)


def checkpoints(folder: Path) -> dict[str, list[tuple[str, float]]]:
    """Every tune trial's checkpoints (name, modification time): a trial run again saves new ones."""
    out: dict[str, list[tuple[str, float]]] = {}
    for path in sorted(folder.glob("tune-*/*/checkpoint_*")):
        out.setdefault(path.parent.name, []).append((path.name, path.stat().st_mtime))
    return out


def histories(uri: str) -> dict[str, tuple[str, str, str | None, list[tuple[int, float]]]]:
    """Per seed run (by name): its id, MLflow status, trial_status tag and eval_return history."""
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("life")
    out = {}
    for run in client.search_runs([exp.experiment_id], max_results=1000):
        if run.data.tags.get(N.TAG_ROLE) == N.ROLE_TRIAL:
            out[run.info.run_name] = (run.info.run_id, run.info.status, run.data.tags.get(N.TAG_TRIAL_STATUS),
                                      [(m.step, m.value) for m in client.get_metric_history(run.info.run_id, "eval_return")])
    return out


@dataclass
class Life:
    folder: Path  # the study resumed with Tune's storage, complete; its archive in folder / "archive"
    fresh: Path  # a fresh store the mid-study archive was imported into, resumed from MLflow alone
    path: Path  # the study file
    told: dict[str, float]  # tune trials Optuna held as told when the driver was killed at a tune trial's end
    saved_at_kill: dict[str, list[tuple[str, float]]]  # their checkpoints then
    done: dict[str, tuple]  # seed runs complete when the driver was killed at a threshold trial's end
    edited_with_storage: tuple[subprocess.CompletedProcess, list[Path]]  # --resume of an edited copy, Tune's
    # storage there, and what it left in a Ray temp folder of its own
    edited_from_mlflow: tuple[subprocess.CompletedProcess, list[Path]]  # the same on the fresh store, no storage
    resumed: subprocess.CompletedProcess  # the last resume with Tune's storage
    recovered: subprocess.CompletedProcess  # the resume on the fresh store


def refused(path: Path, cwd: Path) -> tuple[subprocess.CompletedProcess, list[Path]]:
    """``--resume`` of an edited study, with Ray pointed at an empty folder of its own (RAY_TMPDIR, short:
    Ray's socket paths are limited): what a started Ray would have left there comes back with the result."""
    ray_tmp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))
    try:
        result = run_study(str(path), "--resume", cwd=cwd, timeout=120, env={**study_env(), "RAY_TMPDIR": str(ray_tmp)})
        return result, list(ray_tmp.rglob("*"))
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)


@pytest.fixture(scope="module")
def life(tmp_path_factory: pytest.TempPathFactory) -> Life:
    root = tmp_path_factory.mktemp("life")
    folder, fresh = root / "study", root / "fresh"
    folder.mkdir()
    fresh.mkdir()
    path, edited = root / "life_space.py", root / "edited_space.py"
    path.write_text(study_text())
    edited.write_text(study_text(grid="[1.0, 0.9, 0.75]", budget=2 * BUDGET))
    uri = f"sqlite:///{folder / 'mlflow.db'}"
    new_store(folder / "mlflow.db")  # the store's tables first
    storage = folder / "ray_results" / "life"

    proc = start(path, folder)
    assert kill_at_event(proc, folder, "life", "tune-trial-end"), "the study ended before a tune trial did"
    optuna_db = f"sqlite:///{storage / 'optuna.db'}"
    (name,) = optuna.get_all_study_names(optuna_db)
    told = {t.user_attrs[TUNE_TRIAL_ID]: t.value for t in optuna.load_study(study_name=name, storage=optuna_db).trials
            if t.state.is_finished() and TUNE_TRIAL_ID in t.user_attrs}
    saved_at_kill = checkpoints(storage)

    proc = start(path, folder, "--resume")
    assert kill_at_event(proc, folder, "life", "threshold-trial-end"), "no threshold trial ended"
    done = {name: h for name, h in histories(uri).items() if h[2] == N.STATUS_COMPLETED}
    mid = root / "mid-archive"
    assert A.main(["export", "--experiment", "life", "--out", str(mid), "--tracking-uri", uri]) == 0

    edited_with_storage = refused(edited, folder)
    resumed = run_study(str(path), "--resume", cwd=folder)
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    assert A.main(["export", "--experiment", "life", "--out", str(folder / "archive"), "--tracking-uri", uri]) == 0

    assert A.main(["import", str(mid), "--tracking-uri", f"sqlite:///{fresh / 'mlflow.db'}"]) == 0
    # Refused after rebuilding the state from MLflow in memory: it must leave no state on this storage, or
    # the storage would look like another study's and the resume below be refused.
    edited_from_mlflow = refused(edited, fresh)
    recovered = run_study(str(path), "--resume", cwd=fresh)
    assert recovered.returncode == 0, recovered.stdout[-3000:] + recovered.stderr[-3000:]
    return Life(folder, fresh, path, told, saved_at_kill, done, edited_with_storage, edited_from_mlflow, resumed,
                recovered)


def test_kill_at_trial_ends_then_resume_to_a_complete_study(life: Life) -> None:
    """The persisted Optuna study and Tune's saved state are reconciled: a trial Optuna held as finished is
    neither told again nor run again; the threshold trial's end is survived too."""
    assert life.told, "no tune trial was told before the kill"
    assert "UpdateFinishedTrialError" not in life.resumed.stdout + life.resumed.stderr
    storage = life.folder / "ray_results" / "life"
    optuna_db = f"sqlite:///{storage / 'optuna.db'}"
    (name,) = optuna.get_all_study_names(optuna_db)
    study = optuna.load_study(study_name=name, storage=optuna_db)
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE and TUNE_TRIAL_ID in t.user_attrs]
    assert len(complete) == 3 and not [t for t in study.trials if t.state == optuna.trial.TrialState.RUNNING]
    assert len({t.user_attrs[TUNE_TRIAL_ID] for t in complete}) == 3
    for trial_id, value in life.told.items():  # neither told again (same value) nor run again (no new checkpoint)
        assert {t.user_attrs[TUNE_TRIAL_ID]: t.value for t in complete}[trial_id] == value
        assert checkpoints(storage)[trial_id] == life.saved_at_kill[trial_id], trial_id
    assert_complete_study(life.folder, "life", TRIALS, BUDGETS)
    assert (life.folder / "reports" / "life" / "summary.json").exists()


def test_resume_refuses_an_edited_study_before_ray(life: Life) -> None:
    """Against the plan Tune's storage holds and, with no storage, against the one MLflow recorded."""
    for refused, ray_left in (life.edited_with_storage, life.edited_from_mlflow):
        assert refused.returncode == 2, refused.stdout[-2000:] + refused.stderr[-2000:]
        assert "error: the threshold stage of study 'life' started with another plan" in refused.stderr
        assert "p_grid: [1.0, 0.75] -> [1.0, 0.9, 0.75]" in refused.stderr
        assert f"budget_steps: {BUDGET} -> {2 * BUDGET}" in refused.stderr and "--name" in refused.stderr
        assert "Traceback" not in refused.stderr and not ray_left, ray_left[:5]  # no Ray session started


def test_resume_from_an_imported_archive_with_mlflow_alone(life: Life) -> None:
    """The archive taken after the kill, imported into a fresh store with no Tune storage: --resume
    continues from MLflow's record; the seed runs it holds complete are not run again (same imported run,
    same history; one the kill caught between its trial_status tag and its end is now ended), the others
    are, and the answer is the one the study resumed with its storage gave."""
    out = life.recovered.stdout
    assert "recovered from MLflow" in out and "[tune] finished before" in out
    assert_complete_study(life.fresh, "life", TRIALS, BUDGETS)
    after = histories(f"sqlite:///{life.fresh / 'mlflow.db'}")
    client = MlflowClient(f"sqlite:///{life.fresh / 'mlflow.db'}")
    assert any(name.startswith("threshold") for name in life.done)
    for name, (run_id, _, status, history) in life.done.items():
        new_id, new_status, new_tag, new_history = after[name]
        assert client.get_run(new_id).data.tags[A.TAG_SOURCE] == run_id, name  # the imported run itself
        assert (new_status, new_tag, new_history) == ("FINISHED", status, history), name
    summary = json.loads((life.fresh / "reports" / "life" / "summary.json").read_text())
    assert summary == json.loads((life.folder / "reports" / "life" / "summary.json").read_text())


def all_runs(uri: str, name: str) -> list:
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(name)
    return [] if exp is None else client.search_runs([exp.experiment_id], max_results=1000)


def test_export_import_twice_and_report_from_the_archive(life: Life, tmp_path: Path, capsys) -> None:
    """export -> import into an empty store -> the same report; a second import adds nothing."""
    archive = life.folder / "archive"
    manifest = json.loads((archive / "manifest.json").read_text())
    assert manifest["format"] == A.FORMAT and manifest["schema_version"] == A.SCHEMA_VERSION
    original = f"sqlite:///{life.folder / 'mlflow.db'}"
    source = all_runs(original, "life")
    runs = 2 + TRIALS["tune"] + TRIALS["threshold"] + 1  # stages, tune and threshold seed runs, analysis
    assert manifest["tables"]["runs"]["rows"] == len(source) == runs
    stages = {s["stage"]: s for s in manifest["study"]["stages"]}
    for run in source:
        if run.data.tags.get(N.TAG_ROLE) == N.ROLE_STAGE:
            entry = stages[run.data.tags[N.TAG_STAGE]]
            assert entry["fingerprint"] == run.data.params["fingerprint"] and entry["state_status"] == "finished"
    assert len(stages["threshold"]["waves"]) == 1 and stages["threshold"]["seed_runs"] == TRIALS["threshold"]
    assert set(stages["tune"]["best_per_p"]) <= {"1", "0.75"} and stages["tune"]["best_per_p"]
    assert manifest["study"]["best_config"] and any(r.endswith("summary.json") for r in manifest["study"]["reports"])
    assert manifest["package_versions"]["recorded_by_runs"]["ray"]
    assert all(p.suffix in (".parquet", ".json", ".md", ".png") for p in archive.rglob("*") if p.is_file())

    target = f"sqlite:///{tmp_path / 'fresh.db'}"
    assert A.main(["import", str(archive), "--tracking-uri", target]) == 0
    assert A.main(["import", str(archive), "--tracking-uri", target]) == 0  # idempotent
    assert f"0 runs added, {runs} already there" in capsys.readouterr().out
    imported = all_runs(target, "life")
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
    assert A.main(["export", "--experiment", "life", "--out", str(second), "--tracking-uri", target]) == 0
    _, tables = A.read_archive(second)
    assert {r["run_id"] for r in tables["runs"]} == {r.info.run_id for r in source} | {new.info.run_id}
    assert not [t for t in tables["tags"] if t["key"].startswith("archive.")]
    parent = {t["run_id"]: t["value"] for t in tables["tags"] if t["key"] == N.TAG_PARENT}
    assert parent[new.info.run_id] == stage.data.tags[A.TAG_SOURCE]  # the stage run's id in the first store
    assert A.import_archive(second, target) == {"imported": 0, "skipped": len(source) + 1}
    assert A.import_archive(second, original) == {"imported": 1, "skipped": len(source)}
    added = next(r for r in all_runs(original, "life") if r.info.run_name == "continued")
    assert added.data.tags[N.TAG_PARENT] == stage.data.tags[A.TAG_SOURCE]
    third = f"sqlite:///{tmp_path / 'third.db'}"
    assert A.import_archive(second, third) == {"imported": len(source) + 1, "skipped": 0}

    out = tmp_path / "report"
    assert report_main(["--archive", str(archive), "--out", str(out)]) == 0
    assert (json.loads((out / "summary.json").read_text())
            == json.loads((life.folder / "reports" / "life" / "summary.json").read_text()))


def rewrite_table(archive: Path, name: str, table: pa.Table) -> None:
    """Replace a table and update its manifest entry, as a crafted archive would."""
    pq.write_table(table, archive / f"{name}.parquet")
    manifest = json.loads((archive / "manifest.json").read_text())
    manifest["tables"][name].update(rows=table.num_rows, sha256=A._sha256(archive / f"{name}.parquet"))
    (archive / "manifest.json").write_text(json.dumps(manifest))


def test_bad_archives_are_refused_and_the_store_left_untouched(life: Life, tmp_path: Path, capsys) -> None:
    """Crafted, truncated and older-schema archives are refused before anything is written."""
    def copy(name: str) -> Path:
        target = tmp_path / name
        shutil.copytree(life.folder / "archive", target)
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


def test_the_dry_runs_power_plan_reads_the_studys_own_runs(life: Life, tmp_path: Path) -> None:
    """The power plan's figures come from the study's own store when its threshold stage has runs, else
    from the committed study of its environment, and a dry run creates no store to look."""
    from study.power_plan import plan_lines, plan_source
    from study.spec import load_study

    spec = load_study(life.path)
    uri = f"sqlite:///{life.folder / 'mlflow.db'}"
    own = plan_source(spec, None, uri)
    assert own.where == f"this study's own runs in {uri}" and own.env["seeds"] == {"1": 2, "0.75": 2}
    lines = plan_lines(spec, own)
    assert lines[0].startswith(f"power plan from this study's own runs in {uri}: seeds per side")
    assert any(line.startswith("  p = 0.75 (2 seeds; 2 at p = 1): ") for line in lines)
    missing = tmp_path / "none.db"
    committed = plan_source(spec, None, f"sqlite:///{missing}")
    assert committed.where.startswith("the committed study ") and committed.env["seeds"]["1"] == 35
    assert not missing.exists()
