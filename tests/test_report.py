"""study.report against a real sqlite MLflow store laid out the way the study runner writes it."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg
from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from study import names
from study.report import ReportResult, main, write_report
from trainables.ppo.metrics import ENTROPY, ENV_STEPS, STABILITY_METRICS

ENV = "Synth-v0"
PS = (1.0, 0.9, 0.8, 0.75, 0.7, 0.65, 0.5)
T = 40  # updates per run


def _histories(rng: np.random.Generator, p: float) -> dict[str, np.ndarray]:
    """Trend + per-seed offset + white noise per metric; entropy drifts upward below p = 0.7."""
    ramp = np.linspace(0.0, 1.0, T)
    out = {}
    for metric in STABILITY_METRICS:
        values = 1.0 - 0.5 * ramp + rng.normal(0.0, 0.02) + rng.normal(0.0, 0.05, T)
        if metric == ENTROPY and p < 0.7:
            values = values + 0.5 * ramp
        out[metric] = values
    return out


def log_threshold_study(
    client: MlflowClient, root: Path, experiment: str, ps: tuple[float, ...], n_seeds: int, seed: int = 0,
    method_at_1: str = "vanilla",
) -> str:
    """Create the experiment, a threshold stage run and one nested trial run per (p, seed); returns its id."""
    rng = np.random.default_rng(seed)
    artifacts = (root / "artifacts" / experiment).as_uri()
    exp_id = client.create_experiment(experiment, artifact_location=artifacts)
    stage = client.create_run(exp_id, run_name=names.STAGE_THRESHOLD,
                              tags={names.TAG_ROLE: names.ROLE_STAGE, names.TAG_STAGE: names.STAGE_THRESHOLD})
    steps = np.arange(1, T + 1) * 1000
    for i, (p, s) in enumerate((p, s) for p in ps for s in range(n_seeds)):
        log_trial(client, exp_id, stage.info.run_id, p, s, _histories(rng, p), steps,
                  method=method_at_1 if p == 1.0 else "subsample", trial_id=f"t{i:03d}")
    client.set_terminated(stage.info.run_id)
    return exp_id


def log_trial(
    client: MlflowClient, exp_id: str, parent_id: str, p: float, seed: int, histories: dict[str, np.ndarray],
    steps: np.ndarray, method: str, trial_id: str, stage: str = names.STAGE_THRESHOLD,
) -> None:
    """One trial run: the runner's tags, and every metric history logged with step = env_steps."""
    run = client.create_run(exp_id, run_name=trial_id, tags={
        names.TAG_ROLE: names.ROLE_TRIAL, names.TAG_STAGE: stage, names.TAG_ENV: ENV,
        names.TAG_METHOD: method,
        names.TAG_P: str(p), names.TAG_SEED: str(seed), names.TAG_TRIAL_ID: trial_id,
        names.TAG_TRIAL_STATUS: names.STATUS_COMPLETED, names.TAG_PARENT: parent_id,
    })
    metrics = [Metric(ENV_STEPS, float(step), 0, int(step)) for step in steps]
    metrics += [Metric(name, float(v), 0, int(step)) for name, values in histories.items()
                for step, v in zip(steps, values)]
    client.log_batch(run.info.run_id, metrics=metrics)
    client.set_terminated(run.info.run_id)


@pytest.fixture(scope="module")
def empty_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A migrated, empty sqlite store, copied by each store below (creating the tables takes seconds)."""
    path = tmp_path_factory.mktemp("empty") / "mlflow.db"
    MlflowClient(tracking_uri=f"sqlite:///{path}").search_experiments()
    return path


def _copy_store(empty_db: Path, root: Path) -> str:
    shutil.copy(empty_db, root / "mlflow.db")
    return f"sqlite:///{root}/mlflow.db"


@pytest.fixture(scope="module")
def store(empty_db: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[str, Path]:
    """Experiments: 'study' (answer p* = 0.7, entropy), 'no-baseline', 'tune-only'."""
    root = tmp_path_factory.mktemp("store")
    uri = _copy_store(empty_db, root)
    client = MlflowClient(tracking_uri=uri)
    exp_id = log_threshold_study(client, root, "study", PS, n_seeds=5)
    # Runs the analysis must not read: a skip_k run (it carries p = 1 too) and a tune-stage trial.
    parent = client.search_runs([exp_id], f"tags.{names.TAG_ROLE} = '{names.ROLE_STAGE}'")[0].info.run_id
    steps = np.arange(1, T + 1) * 1000
    bogus = {m: np.full(T, 50.0) for m in STABILITY_METRICS}
    log_trial(client, exp_id, parent, 1.0, 9, bogus, steps, method="skip_k", trial_id="skip")
    log_trial(client, exp_id, parent, 1.0, 9, bogus, steps, method="vanilla", trial_id="tune",
              stage=names.STAGE_TUNE)
    log_threshold_study(client, root, "no-baseline", (0.9, 0.5), n_seeds=2)
    tune_id = client.create_experiment("tune-only", artifact_location=(root / "artifacts" / "tune").as_uri())
    tune_parent = client.create_run(tune_id, tags={names.TAG_ROLE: names.ROLE_STAGE, names.TAG_STAGE: "tune"})
    log_trial(client, tune_id, tune_parent.info.run_id, 1.0, 0, bogus, steps, method="vanilla", trial_id="t",
              stage=names.STAGE_TUNE)
    return uri, root


@pytest.fixture(scope="module")
def study_report(store: tuple[str, Path]) -> tuple[ReportResult, list[str]]:
    uri, root = store
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = write_report("study", uri, root / "report")
    return result, [str(w.message) for w in caught]


def test_report_finds_the_known_p_star(study_report: tuple[ReportResult, list[str]]) -> None:
    result, _ = study_report
    assert result.p_star == {ENV: 0.7}
    env = result.analysis.envs[ENV]
    assert env.first_breaking == (ENTROPY,) and env.breaking_p == 0.65
    assert env.n_seeds == {p: 5 for p in PS}  # the skip_k and tune-stage runs were not read
    text = result.report_path.read_text()
    assert "| Synth-v0 | 0.7 | entropy (p = 0.65) | 0.75 |" in text
    assert "| 0.65 | entropy | does not agree | level (does not agree) |" in text


def test_skipped_runs_are_reported(study_report: tuple[ReportResult, list[str]]) -> None:
    result, caught = study_report
    assert any("method 'skip_k' is not one of vanilla, subsample" in w for w in caught)
    assert "method 'skip_k' is not one of" in result.report_path.read_text()


def test_report_files_exist_and_pngs_are_valid_images(study_report: tuple[ReportResult, list[str]]) -> None:
    result, _ = study_report
    out = result.report_path.parent
    assert sorted(p.name for p in out.iterdir()) == [
        "Synth-v0_agreement.png", "Synth-v0_curves.png", "report.md"]
    text = result.report_path.read_text()
    for path in result.figure_paths:
        assert f"]({path.name})" in text  # embedded by a relative path
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        pixels = mpimg.imread(path)
        assert pixels.ndim == 3 and min(pixels.shape[:2]) > 200
        assert pixels.std() > 0.01  # not a blank canvas


def test_analysis_run_holds_the_report_as_artifacts(
    store: tuple[str, Path], study_report: tuple[ReportResult, list[str]]
) -> None:
    result, _ = study_report
    run = MlflowClient(tracking_uri=store[0]).get_run(result.analysis_run_id)
    assert run.data.tags[names.TAG_ROLE] == names.ROLE_ANALYSIS
    assert run.info.run_name == "analysis" and run.info.status == "FINISHED"
    artifacts = {a.path for a in MlflowClient(tracking_uri=store[0]).list_artifacts(result.analysis_run_id)}
    assert artifacts == {"report.md", "Synth-v0_curves.png", "Synth-v0_agreement.png"}


@pytest.mark.parametrize(("experiment", "message"), [
    ("nope", r"error: unknown experiment 'nope' at sqlite:///.*; experiments: Default, no-baseline, study, "
             r"tune-only"),
    ("tune-only", r"error: experiment 'tune-only' has no threshold-stage runs"),
    ("no-baseline", r"error: env 'Synth-v0': no baseline runs with p = 1; found p = 0.9, 0.5"),
    (None, r"error: several experiments have threshold-stage runs \(no-baseline, study\); pick one"),
])
def test_bad_input_exits_2_with_a_message(
    store: tuple[str, Path], capsys: pytest.CaptureFixture[str], experiment: str | None, message: str
) -> None:
    uri, root = store
    argv = ["--tracking-uri", uri, "--out", str(root / "unused")]
    argv += ["--experiment", experiment] if experiment else []
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert "Traceback" not in err
    assert not (root / "unused").exists()


def test_single_seed_warns_and_still_writes_the_report(
    empty_db: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    uri = _copy_store(empty_db, tmp_path)
    log_threshold_study(MlflowClient(tracking_uri=uri), tmp_path, "single", (1.0, 0.75), n_seeds=1)
    monkeypatch.chdir(tmp_path)
    assert main(["--tracking-uri", uri]) == 0  # the only experiment with threshold runs; default --out
    captured = capsys.readouterr()
    assert "warning: env 'Synth-v0': CIs need >= 2 seeds per p" in captured.err
    summary_row = r"^Synth-v0\s+1\s+insufficient data at p = 0\.75\s+0\.75$"
    assert re.search(summary_row, captured.out, re.M), captured.out
    out = tmp_path / "reports" / "single"
    assert (out / "report.md").is_file() and (out / "Synth-v0_agreement.png").is_file()
    assert "insufficient data" in (out / "report.md").read_text()


def test_module_entry_point_reports_errors_without_traceback(store: tuple[str, Path]) -> None:
    command = [sys.executable, "-m", "study.report", "--tracking-uri", store[0], "--experiment", "nope"]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 2
    assert "error: unknown experiment 'nope'" in proc.stderr and "Traceback" not in proc.stderr
