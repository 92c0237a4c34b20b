"""study.report against a real sqlite MLflow store laid out the way the study runner writes it."""

from __future__ import annotations

import itertools
import json
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from matplotlib import colors as matplotlib_colors
from matplotlib import image as mpimg
from matplotlib import pyplot as plt
from mlflow.entities import Param
from mlflow.tracking import MlflowClient

from records import names
from records.archive import write_run_data
from trainables.ppo import metrics as M
from analysis.summary import analysis_summary
from analysis.margins import ENV_FACTS, EnvFacts
from analysis.report import (
    ReportResult, analysis_runs, find_experiment, grid_metrics, main, write_report,
)
from tests.study_helpers import new_store
from trainables.ppo.metrics import (
    ENTROPY, ENTROPY_SQUASHED, ENV_STEPS, EVAL_RETURN, GRAD_NOISE_SCALE, KL_AFTER, RETURN_MEAN, STABILITY_METRICS,
)

ENV = "CartPole-v1"
PS = (1.0, 0.9, 0.8, 0.7, 0.65, 0.5)
T = 60  # updates per run, 1000 env steps each
N_SEEDS = 5
ROLLOUT = 1000
STEPS = np.arange(1, T + 1) * 1000
# One noise pattern shared by every run: every seed's update-to-update variability is then identical,
# so the variability criteria are exactly equivalent and the known answer rests on levels and return.
PATTERN = np.random.default_rng(123).normal(0.0, 0.02, T)


def _histories(rng: np.random.Generator, p: float, mechanism: bool = False) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(steps, values) per metric: trend + per-seed offset + the shared pattern; entropy drifts upward
    below p = 0.7; eval_return rises to 100 over the first 40% of training, one evaluation every 2 updates."""
    ramp = np.linspace(0.0, 1.0, T)
    out = {}
    for metric in STABILITY_METRICS:
        if metric == EVAL_RETURN:
            continue
        values = 1.0 - 0.5 * ramp + rng.normal(0.0, 0.003) + PATTERN
        if metric == ENTROPY and p < 0.7:
            values = values + 0.5 * ramp
        out[metric] = (STEPS, values)
    out[RETURN_MEAN] = (STEPS, 40.0 + PATTERN)
    eval_steps = STEPS[1::2]
    out[EVAL_RETURN] = (eval_steps, 100.0 * np.minimum(eval_steps / (0.4 * T * 1000), 1.0) + rng.normal(0.0, 0.5))
    if mechanism:
        out[KL_AFTER] = (STEPS, 0.01 + 0.001 * ramp)
        out[ENTROPY_SQUASHED] = (STEPS, 0.6 - 0.1 * ramp)
        # Signals alternate 1.5 and 0.5 (mean 1) with traces 250 (blocks 500): the pooled noise scales are
        # 250 and 500 and the design effect 2, while a mean of the per-update ratios would say 333 / 667.
        signal = np.where(np.arange(T) % 2 == 0, 1.5, 0.5)
        out[GRAD_NOISE_SCALE] = (STEPS, 250.0 / signal)
        out[M.GRAD_NOISE_TRACE], out[M.GRAD_NOISE_SIGNAL] = (STEPS, np.full(T, 250.0)), (STEPS, signal)
        out[M.GRAD_NOISE_TRACE_BLOCKS], out[M.GRAD_NOISE_SIGNAL_BLOCKS] = (STEPS, np.full(T, 500.0)), (STEPS, signal)
        out[M.GRAD_DESIGN_EFFECT] = (STEPS, np.full(T, 2.0))
        for k, name in zip(M.TRANSITION_LAGS, M.GRAD_COSINE_LAGS):
            out[name] = (STEPS, np.full(T, 0.4 / k))
        out[M.GRAD_COSINE_RANDOM_PAIRS] = (STEPS, np.full(T, 0.01))
    return out


def log_trial(
    client: MlflowClient, exp_id: str, parent_id: str, p: float, seed: int,
    histories: dict[str, tuple[np.ndarray, np.ndarray]], method: str, trial_id: str,
    stage: str = names.STAGE_THRESHOLD, status: str | None = names.STATUS_COMPLETED, env_id: str = ENV,
) -> str:
    """One trial run: the runner's tags and params, every metric history logged with step = env_steps."""
    tags = {names.TAG_ROLE: names.ROLE_TRIAL, names.TAG_STAGE: stage, names.TAG_ENV: env_id,
            names.TAG_METHOD: method, names.TAG_P: str(p), names.TAG_SEED: str(seed),
            names.TAG_TRIAL_ID: trial_id, names.TAG_PARENT: parent_id}
    if status is not None:
        tags[names.TAG_TRIAL_STATUS] = status
    run = client.create_run(exp_id, run_name=trial_id, tags=tags)
    points = [(ENV_STEPS, float(step), int(step)) for step in STEPS]
    points += [(name, float(v), int(step)) for name, (steps, values) in histories.items()
               for step, v in zip(steps, values)]
    # What log_batch writes, in one transaction (log_batch took 12 s for this file's 60 runs).
    write_run_data(client, run.info.run_id, [{"key": "rollout_steps", "value": str(ROLLOUT)}],
                   [k for k, _, _ in points], [v for _, v, _ in points], [0] * len(points), [s for _, _, s in points])
    client.set_terminated(run.info.run_id)
    return run.info.run_id


def log_threshold_study(
    client: MlflowClient, root: Path, experiment: str, ps: tuple[float, ...], n_seeds: int, seed: int = 0,
    envs: tuple[str, ...] = (ENV,), mechanism: bool = False,
) -> tuple[str, str]:
    """The experiment, a threshold stage run and one nested trial run per (env, p, seed); (exp id, stage id)."""
    rng = np.random.default_rng(seed)
    exp_id = client.create_experiment(experiment, artifact_location=(root / "artifacts" / experiment).as_uri())
    stage = client.create_run(exp_id, run_name=names.STAGE_THRESHOLD,
                              tags={names.TAG_ROLE: names.ROLE_STAGE, names.TAG_STAGE: names.STAGE_THRESHOLD})
    for env_id in envs:
        for i, (p, s) in enumerate((p, s) for p in ps for s in range(n_seeds)):
            log_trial(client, exp_id, stage.info.run_id, p, s, _histories(rng, p, mechanism),
                      method="vanilla" if p == 1.0 else "subsample", trial_id=f"t{i:03d}", env_id=env_id)
    client.set_terminated(stage.info.run_id)
    return exp_id, stage.info.run_id


@pytest.fixture(scope="module")
def empty_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A migrated, empty sqlite store, copied by each store below (creating the tables takes seconds)."""
    path = tmp_path_factory.mktemp("empty") / "mlflow.db"
    new_store(path)
    return path


def _copy_store(empty_db: Path, root: Path) -> str:
    shutil.copy(empty_db, root / "mlflow.db")
    return f"sqlite:///{root}/mlflow.db"


@pytest.fixture(scope="module")
def store(empty_db: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[str, Path, str]:
    """Experiments: 'study' (answer p* = 0.7, entropy; with every kind of extra run), 'no-baseline',
    'tune-only'. Returns (uri, root, id of the threshold stage run of 'study' that holds its trials)."""
    root = tmp_path_factory.mktemp("store")
    uri = _copy_store(empty_db, root)
    client = MlflowClient(tracking_uri=uri)
    exp_id, old_stage = log_threshold_study(client, root, "study", PS, n_seeds=N_SEEDS, mechanism=True)
    # A later threshold stage run that holds no trials (started, then left): the analysis reads, and nests
    # under, the latest stage run that has trial runs.
    empty = client.create_run(exp_id, run_name=names.STAGE_THRESHOLD,
                              tags={names.TAG_ROLE: names.ROLE_STAGE, names.TAG_STAGE: names.STAGE_THRESHOLD})
    client.set_terminated(empty.info.run_id)
    rng = np.random.default_rng(99)
    bogus = {m: (STEPS, np.full(T, 50.0)) for m in STABILITY_METRICS}
    # Runs the analysis must not read: a skip_k run (it carries p = 1 too), a tune-stage trial, and
    # threshold trials the scheduler stopped or that failed.
    log_trial(client, exp_id, old_stage, 1.0, 9, bogus, method="skip_k", trial_id="skip")
    log_trial(client, exp_id, old_stage, 1.0, 9, bogus, method="vanilla", trial_id="tune", stage=names.STAGE_TUNE)
    log_trial(client, exp_id, old_stage, 0.9, 7, bogus, method="subsample", trial_id="stopped",
              status=names.STATUS_STOPPED)
    log_trial(client, exp_id, old_stage, 0.8, 8, bogus, method="subsample", trial_id="failed", status="failed")
    # A seed of p = 0.5 (below the answer) that diverged a third of the way in.
    diverged = {m: (s[s <= 20_000], v[s <= 20_000]) for m, (s, v) in _histories(rng, 0.5).items()}
    log_trial(client, exp_id, old_stage, 0.5, 9, diverged, method="subsample", trial_id="div", status="diverged")
    # The steps_matched arm at two p values.
    for p in (1.0, 0.7):
        for s in range(3):
            log_trial(client, exp_id, old_stage, p, s, _histories(rng, 1.0), method="steps_matched",
                      trial_id=f"sm{p}{s}")
    log_threshold_study(client, root, "no-baseline", (0.9, 0.5), n_seeds=3)
    tune_id = client.create_experiment("tune-only", artifact_location=(root / "artifacts" / "tune").as_uri())
    tune_parent = client.create_run(tune_id, tags={names.TAG_ROLE: names.ROLE_STAGE, names.TAG_STAGE: "tune"})
    log_trial(client, tune_id, tune_parent.info.run_id, 1.0, 0, bogus, method="vanilla", trial_id="t",
              stage=names.STAGE_TUNE)
    return uri, root, old_stage


@pytest.fixture(scope="module")
def study_report(store: tuple[str, Path, str]) -> tuple[ReportResult, list[str]]:
    uri, root, _ = store
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = write_report("study", uri, root / "report")
    return result, [str(w.message) for w in caught]


def test_report_finds_the_known_p_star(study_report: tuple[ReportResult, list[str]]) -> None:
    result, _ = study_report
    assert result.p_star == {ENV: 0.7}
    env = result.analysis.envs[ENV]
    assert (env.stop_p, env.stop_metric, env.stop_criterion, env.p_different) == (0.65, ENTROPY, "level_tail", 0.65)
    assert env.n_seeds == {1.0: 5, 0.9: 5, 0.8: 5, 0.7: 5, 0.65: 5, 0.5: 6}  # extra runs were not read
    assert env.facts == ENV_FACTS[ENV]
    text = result.report_path.read_text()
    assert re.search(r"^\| CartPole-v1 \| 0\.7 \| \(0\.65, 0\.7\]: p = 0\.65 shown different \(fixed sequence up from the lowest p\) "
                     r"\| kl [\d.]+, entropy 0\.7, [^|]* \| p = 0\.65: entropy level_tail different[^|]* \| 0\.75 \|$",
                     text, re.M), text[:2000]
    criteria = (result.report_path.parent / "CartPole-v1_criteria.md").read_text()  # every criterion, linked
    assert "- every criterion of every p: [CartPole-v1_criteria.md](CartPole-v1_criteria.md)" in text
    assert re.search(r"^\| 0\.65 \| entropy \| level_tail \(deciding\) \| different \(adjusted\) \|", criteria, re.M)
    assert "| p | metric | criterion |" not in text  # the full table is not in report.md
    assert "| entropy | 0.7 | p = 0.65: level_tail different | not tested |" in text  # its own walk


def test_method_section_states_the_margins_and_alpha_used(study_report: tuple[ReportResult, list[str]]) -> None:
    text = study_report[0].report_path.read_text()
    assert "at level 0.9 (two one-sided tests at 0.05)" in text
    assert "1 look (a fixed seed list): alpha is not split" in text
    assert "| kl | level (ratio of means, Fieller) | factor 1.5 either way |" in text
    assert "The kl criteria judge `kl_after`" in text
    assert "| eval_return | final_return (a drop hurts) | 0.1 x (baseline final return - random return) |" in text
    assert "random-policy return 23.68 (from the table in analysis/margins.py); return range 0 to 500" in text
    assert re.search(r"windows \(env_steps\): final \[48k, 60k\]; tail \[30k, 60k\]; learning \[0, \d+k\]", text)
    assert "budget 60k env_steps per run" in text


def test_runs_left_out_skipped_and_diverged_are_listed(study_report: tuple[ReportResult, list[str]]) -> None:
    result, caught = study_report
    text = result.report_path.read_text()
    assert any("method 'skip_k' is not one of vanilla, subsample, steps_matched" in w for w in caught)
    assert "## Runs left out by status" in text
    assert re.search(r"env 'CartPole-v1' subsample p=0\.9 seed=7 \(run \w+\): trial_status 'stopped'", text)
    assert re.search(r"env 'CartPole-v1' subsample p=0\.8 seed=8 \(run \w+\): trial_status 'failed'", text)
    assert "- diverged seeds: p=0.5 seed 9 (at 20000)" in text
    summary = json.loads(result.summary_path.read_text())
    assert len(summary["left_out_runs"]) == 2
    assert summary["envs"][ENV]["diverged"] == [{"p": 0.5, "seed": 9, "last_env_steps": 20000.0}]


def test_summary_json_is_the_analysis_summary(study_report: tuple[ReportResult, list[str]]) -> None:
    result, _ = study_report
    summary = json.loads(result.summary_path.read_text())
    expected = json.loads(json.dumps(analysis_summary(result.analysis, "study")))
    # Beside the analysis: each environment's mechanism numbers, those report.md's mechanism tables show.
    mechanisms = {env_id: env.pop("mechanism") for env_id, env in summary["envs"].items()}
    # And the settleability and dose-response blocks (analysis.settle, analysis.dose).
    # And where the return range came from and why there is no p* (analysis.report; null here).
    extra = {env_id: {k: env.pop(k) for k in ("p_star_settleable", "not_settleable", "dose", "return_range_source",
                                              "no_p_star")}
             for env_id, env in summary["envs"].items()}
    assert extra[ENV]["dose"]["per_metric"].keys() == {m for m in summary["envs"][ENV]["per_metric"]}
    assert {k: v for k, v in summary.items() if k != "left_out_runs"} == expected
    assert set(mechanisms[ENV]) == {"rollout_steps", "at_p1", "per_p", "arms"}
    env = summary["envs"][ENV]
    assert (env["p_star"], env["p_different"]) == (0.7, 0.65)
    assert env["verdicts"]["0.65"]["entropy"]["verdict"] == "different"
    assert env["verdicts"]["0.9"]["eval_return"]["verdict"] == "equivalent"


def test_mechanism_inputs_and_the_steps_matched_arm_are_shown(study_report: tuple[ReportResult, list[str]]) -> None:
    text = study_report[0].report_path.read_text()
    assert "### Mechanism at p = 1 (not judged)" in text and "Beside p* = 0.7 and each metric's own threshold" in text
    # The lag-k curve at p = 1, then the noise scales as ratios of means (every update counted).
    assert "| lag1 | lag2 | lag4 | lag8 | lag16 | lag64 | random_pairs |" in text
    assert "| 0.4 [0.4, 0.4] | 0.2 [0.2, 0.2] | 0.1 [0.1, 0.1] | 0.05 [0.05, 0.05] | 0.025 [0.025, 0.025] " in text
    assert ("| grad_noise_scale | grad_noise_scale_blocks | grad_design_effect | B_simple / T | T / design effect |"
            in text)
    # The tail (31 updates) holds 15 signals of 1.5 and 16 of 0.5: 250 / 0.9839 = 254.1 (a mean of the
    # per-update ratios would say 338.7).
    assert "| 254.1 [254.1, 254.1] | 508.2 [508.2, 508.2] | 2 [2, 2] | 0.2541 [0.2541, 0.2541] | 500 [500, 500] |" in text
    # kl_after is judged: the in-update kl is among the inputs per p, said to depend on the step count.
    assert ("| p | kl | entropy_squashed | grad_noise_scale | grad_noise_scale_blocks | grad_design_effect "
            "| grad_cosine_lag1 | grad_cosine_random_pairs |") in text
    assert "`kl` is the paper's in-update estimate, which depends on the number of optimizer steps" in text
    assert "### Control arms" in text and "| p | subsample | steps_matched |" in text
    assert re.search(r"^\| 0\.7 \| [\d.]+ \[[\d.]+, [\d.]+\] \(5\) \| [\d.]+ \[[\d.]+, [\d.]+\] \(3\) \|$", text, re.M)
    # The table has p = 1 (vanilla, for reference) and the p where a control ran; no row of p = 0.9.
    arms = text.split("### Control arms")[1].split("###")[0]
    assert [line.split(" | ")[0] for line in arms.splitlines() if re.match(r"\| [\d.]+ \|", line)] == ["| 1", "| 0.7"]


def test_report_files_exist_and_pngs_are_valid_images(study_report: tuple[ReportResult, list[str]]) -> None:
    result, _ = study_report
    out = result.report_path.parent
    assert sorted(p.name for p in out.iterdir()) == [
        "CartPole-v1_arms.png", "CartPole-v1_criteria.md", "CartPole-v1_curves.png", "CartPole-v1_dose.png",
        "CartPole-v1_verdicts.png", "report.md", "summary.json"]
    text = result.report_path.read_text()
    for path in result.figure_paths:
        assert f"]({path.name})" in text  # embedded by a relative path
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        pixels = mpimg.imread(path)
        assert pixels.ndim == 3 and min(pixels.shape[:2]) > 200
        assert pixels.std() > 0.01  # not a blank canvas
    env = result.analysis.envs[ENV]
    assert grid_metrics(env) == STABILITY_METRICS
    grid = mpimg.imread(out / "CartPole-v1_verdicts.png")
    assert grid.shape[1] == pytest.approx(100 * (1.9 * len(STABILITY_METRICS) + 2.5), abs=2)  # width from metrics
    # The curves plot: the six judged metrics (kl's panel is kl_after), then the unjudged return_mean, kl
    # and entropy_squashed logged here (the gradient diagnostics are in the tables): 9 panels, 3 rows.
    curves = mpimg.imread(out / "CartPole-v1_curves.png")
    assert curves.shape[0] == pytest.approx(100 * (3.4 * 3 + 0.6), abs=2)


def test_analysis_run_is_nested_holds_p_star_and_the_files(
    store: tuple[str, Path, str], study_report: tuple[ReportResult, list[str]]
) -> None:
    result, _ = study_report
    client = MlflowClient(tracking_uri=store[0])
    run = client.get_run(result.analysis_run_id)
    assert run.data.tags[names.TAG_ROLE] == names.ROLE_ANALYSIS
    assert run.data.tags[names.TAG_STAGE] == names.STAGE_THRESHOLD
    assert run.data.tags[names.TAG_PARENT] == store[2]  # the stage run whose trials it analysed
    assert run.data.tags["p_star"] == "0.7" and run.data.metrics["p_star"] == 0.7
    assert "| CartPole-v1 | 0.7 | (0.65, 0.7]: p = 0.65 shown different (fixed sequence up from the lowest p) |" in run.data.tags[names.TAG_NOTE]
    assert run.info.run_name == "analysis" and run.info.status == "FINISHED"
    artifacts = {a.path for a in client.list_artifacts(result.analysis_run_id)}
    assert artifacts == {"report.md", "summary.json", "CartPole-v1_curves.png", "CartPole-v1_verdicts.png",
                         "CartPole-v1_dose.png", "CartPole-v1_arms.png", "CartPole-v1_criteria.md"}
    # The run's report.md links each figure and the criteria file as the MLflow UI opens them (the UI
    # writes a relative image as literal text); the copy on disk keeps the relative embeds.
    logged = Path(client.download_artifacts(result.analysis_run_id, "report.md", str(result.report_path.parent.parent
                                                                                     / "dl"))).read_text()
    exp_id = run.info.experiment_id
    route = f"#/experiments/{exp_id}/runs/{result.analysis_run_id}/artifacts/"
    targets = re.findall(r"\]\((#/[^)]+)\)", logged)
    assert {t.split("/artifacts/")[1].split("?")[0] for t in targets} == artifacts - {"report.md", "summary.json"}
    assert all(t.startswith(route) and t.endswith("?workflowType=machine_learning") for t in targets)
    assert not re.search(r"\]\((?![#a-z]+:|#)[^)]*\)", logged)  # no relative link or image is left
    assert "![curves](CartPole-v1_curves.png)" in result.report_path.read_text()
    assert "[curves: open CartPole-v1_curves.png](" + route + "CartPole-v1_curves.png?" in logged
    criteria = Path(client.download_artifacts(result.analysis_run_id, "CartPole-v1_criteria.md",
                                              str(result.report_path.parent.parent / "dl"))).read_text()
    assert f"[report.md]({route}report.md?workflowType=machine_learning)" in criteria


def test_a_rerun_replaces_the_previous_analysis_run(empty_db: Path, tmp_path: Path) -> None:
    uri = _copy_store(empty_db, tmp_path)
    client = MlflowClient(tracking_uri=uri)
    _, stage_id = log_threshold_study(client, tmp_path, "two-envs", (1.0, 0.9, 0.6), n_seeds=3,
                                      envs=(ENV, "Acrobot-v1"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        first = write_report("two-envs", uri, tmp_path / "r1")
        second = write_report("two-envs", uri, tmp_path / "r2", alpha=0.1, looks=2)
    assert second.replaced_runs == (first.analysis_run_id,)
    assert client.get_run(first.analysis_run_id).info.lifecycle_stage == "deleted"
    live = analysis_runs(client, find_experiment(client, "two-envs"), stage_id)
    assert [r.info.run_id for r in live] == [second.analysis_run_id]
    run = client.get_run(second.analysis_run_id)
    assert set(run.data.metrics) == {"p_star_CartPole-v1", "p_star_Acrobot-v1"}  # one per env
    assert run.data.params == {"alpha": "0.1", "looks": "2"}
    text = second.report_path.read_text()
    # The report spends alpha by O'Brien-Fleming over the looks (the even split gave 0.05 here).
    assert ("O'Brien-Fleming spending over the looks at information fractions 0.5, 1: this look's one-sided "
            "level is 0.09401") in text
    # Without mechanism inputs or a steps_matched arm the report says nothing about them.
    assert "Mechanism inputs" not in text and "steps_matched arm" not in text
    assert not list((tmp_path / "r2").glob("*_arms.png")) and "control arms" not in text


def test_facts_can_be_given_for_an_env_outside_the_table(empty_db: Path, tmp_path: Path) -> None:
    uri = _copy_store(empty_db, tmp_path)
    log_threshold_study(MlflowClient(tracking_uri=uri), tmp_path, "synth", (1.0, 0.9), n_seeds=3, envs=("Synth-v0",))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = write_report("synth", uri, tmp_path / "r", facts={"Synth-v0": EnvFacts(-10.0, 2, "given")})
    assert result.analysis.envs["Synth-v0"].facts.random_return == -10.0
    assert json.loads(result.summary_path.read_text())["envs"]["Synth-v0"]["random_return_source"] == "given"


@pytest.mark.parametrize(("experiment", "message"), [
    ("nope", r"error: unknown experiment 'nope' at sqlite:///.*; experiments: Default, no-baseline, study, "
             r"tune-only"),
    ("tune-only", r"error: experiment 'tune-only' has no threshold-stage runs"),
    ("no-baseline", r"error: env 'CartPole-v1': no baseline runs with p = 1; found p = 0.9, 0.5"),
    (None, r"error: several experiments have threshold-stage runs \(no-baseline, study\); pick one"),
])
def test_bad_input_exits_2_with_a_message(
    store: tuple[str, Path, str], capsys: pytest.CaptureFixture[str], experiment: str | None, message: str
) -> None:
    uri, root, _ = store
    argv = ["--tracking-uri", uri, "--out", str(root / "unused")]
    argv += ["--experiment", experiment] if experiment else []
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert "Traceback" not in err
    assert not (root / "unused").exists()


def test_two_seeds_warn_and_still_write_an_insufficient_report(
    empty_db: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    uri = _copy_store(empty_db, tmp_path)
    log_threshold_study(MlflowClient(tracking_uri=uri), tmp_path, "few", (1.0, 0.75), n_seeds=2)
    monkeypatch.chdir(tmp_path)
    assert main(["--tracking-uri", uri]) == 0  # the only experiment with threshold runs; default --out
    captured = capsys.readouterr()
    assert "warning: env 'CartPole-v1': a verdict needs >= 3 seeds per side (p=1: 2, p=0.75: 2 seed(s))" in captured.err
    summary_row = (r"^CartPole-v1\s+1\s+\(-, 1\]: no p < 1 shown equivalent, no p shown different \(fixed sequence up from the lowest p\)\s+kl 1, .*"
                   r"p = 0\.75: \w+ \w+ insufficient .*\s+0\.75$")
    assert re.search(summary_row, captured.out, re.M), captured.out
    out = tmp_path / "reports" / "few"
    assert (out / "report.md").is_file() and (out / "CartPole-v1_verdicts.png").is_file()
    assert json.loads((out / "summary.json").read_text())["envs"][ENV]["open_p"] == [1.0, 0.75]


def test_module_entry_point_reports_errors_without_traceback(store: tuple[str, Path, str]) -> None:
    command = [sys.executable, "-m", "study.report", "--tracking-uri", store[0], "--experiment", "nope"]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 2
    assert "error: unknown experiment 'nope'" in proc.stderr and "Traceback" not in proc.stderr


def _second_stage(client: MlflowClient, exp_id: str, ps: tuple[float, ...], n_seeds: int,
                  params: dict[str, str] | None = None) -> str:
    """Another threshold stage run (started later) of the experiment, with its own trial runs."""
    rng = np.random.default_rng(7)
    stage = client.create_run(exp_id, run_name=names.STAGE_THRESHOLD,
                              tags={names.TAG_ROLE: names.ROLE_STAGE, names.TAG_STAGE: names.STAGE_THRESHOLD})
    if params:
        client.log_batch(stage.info.run_id, params=[Param(k, v) for k, v in params.items()])
    for i, (p, s) in enumerate((p, s) for p in ps for s in range(n_seeds)):
        log_trial(client, exp_id, stage.info.run_id, p, s, _histories(rng, p),
                  method="vanilla" if p == 1.0 else "subsample", trial_id=f"u{i:03d}")
    client.set_terminated(stage.info.run_id)
    return stage.info.run_id


def test_a_report_replaces_only_the_analysis_runs_of_the_stage_run_it_analyses(empty_db: Path, tmp_path: Path) -> None:
    uri = _copy_store(empty_db, tmp_path)
    client = MlflowClient(tracking_uri=uri)
    exp_id, first_stage = log_threshold_study(client, tmp_path, "rerun", (1.0, 0.9), n_seeds=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        first = write_report("rerun", uri, tmp_path / "r1")
        second_stage = _second_stage(client, exp_id, (1.0, 0.8), n_seeds=3)  # the stage run afresh
        second = write_report("rerun", uri, tmp_path / "r2")
    assert client.get_run(second.analysis_run_id).data.tags[names.TAG_PARENT] == second_stage
    assert second.replaced_runs == ()
    # The first stage run keeps its own analysis.
    assert client.get_run(first.analysis_run_id).info.lifecycle_stage == "active"
    experiment = find_experiment(client, "rerun")
    assert [r.info.run_id for r in analysis_runs(client, experiment, first_stage)] == [first.analysis_run_id]


def test_a_report_by_hand_uses_the_settings_the_stage_run_recorded(
    empty_db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from analysis.margins import Margins
    from analysis.loader import AnalysisSettings

    uri = _copy_store(empty_db, tmp_path)
    client = MlflowClient(tracking_uri=uri)
    exp_id, _ = log_threshold_study(client, tmp_path, "recorded", (1.0, 0.9), n_seeds=3)
    # Without recorded settings: the defaults, and a note that says so.
    assert main(["--tracking-uri", uri, "--experiment", "recorded", "--out", str(tmp_path / "r0")]) == 0
    assert "records no analysis settings; using the default margins, alpha 0.05, 1 look and kl_after" in capsys.readouterr().out
    settings = AnalysisSettings(Margins(eval_return=0.2, kl=2.0), alpha=0.05, looks=3)
    _second_stage(client, exp_id, (1.0, 0.9), n_seeds=3, params=settings.to_params())
    assert main(["--tracking-uri", uri, "--experiment", "recorded", "--out", str(tmp_path / "r1")]) == 0
    assert "records no analysis settings" not in capsys.readouterr().out
    summary = json.loads((tmp_path / "r1" / "summary.json").read_text())
    assert summary["margins"]["eval_return"] == 0.2 and summary["margins"]["kl"] == 2.0
    text = (tmp_path / "r1" / "report.md").read_text()
    assert ("O'Brien-Fleming spending over the looks at information fractions 0.333, 0.667, 1: this look's "
            "one-sided level is 0.04506") in text  # the even split gave 0.01667
    assert AnalysisSettings.from_params(settings.to_params()) == settings
    with pytest.raises(ValueError, match=r"analysis params cannot be read: .*unknown margin 'kll'"):
        AnalysisSettings.from_params({names.PARAM_MARGINS: '{"kll": 2}'})


def test_a_seed_run_still_training_is_left_out_not_read_as_complete(tmp_path: Path) -> None:
    """A study looked at mid-wave: a run with no trial_status yet and MLflow status RUNNING stops part-way;
    counting it as complete (what a missing tag means for stores written before the tag) would judge a
    truncated run."""
    from analysis.loader import load_threshold_runs

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp_id, stage_id = log_threshold_study(client, tmp_path, "midwave", (1.0, 0.9), n_seeds=3)
    rng = np.random.default_rng(1)
    running = log_trial(client, exp_id, stage_id, 0.9, 3, _histories(rng, 0.9), method="subsample",
                        trial_id="busy", status=None)
    client.update_run(running, status="RUNNING")  # as a trial that is still training leaves it
    log_trial(client, exp_id, stage_id, 0.9, 4, _histories(rng, 0.9), method="subsample",
              trial_id="old", status=None)  # finished, from before the tag: counts as completed
    loaded = load_threshold_runs(client, client.get_experiment(exp_id), stage_id)
    assert len(loaded.runs) == 3 + 3 + 1 and all(k.seed != 3 or k.p != 0.9 for k in loaded.runs)
    assert [w for w in loaded.left_out if "still running" in w] == [
        f"env '{ENV}' subsample p=0.9 seed=3 (run {running}): still running (no trial_status yet)"]
    assert any(k.p == 0.9 and k.seed == 4 for k in loaded.runs)


# -- the report read at a glance (issue 34 items 3 and 4) -------------------------------------------------

def _open_analysis():  # type: ignore[no-untyped-def]
    """An analysis (no MLflow) whose stop is inconclusive: critic_loss varies by a factor e^0.4 from seed to
    seed, so 5 seeds a side cannot tell x1.0 from the margin x1.5 at p = 0.9; every other metric agrees."""
    from analysis.model import History, RunKey, SeedRun
    from analysis.walk import analyse

    rng = np.random.default_rng(5)
    runs = {}
    for p in (1.0, 0.9):
        for s in range(5):
            h = _histories(rng, p)
            steps, values = h[M.CRITIC_LOSS]
            h[M.CRITIC_LOSS] = (steps, 50.0 * np.exp(rng.normal(0.0, 0.4)) * np.exp(0.01 * PATTERN) + 0 * values)
            runs[RunKey(ENV, p, s)] = SeedRun({k: History(np.asarray(a, float), np.asarray(b, float))
                                               for k, (a, b) in h.items()})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return analyse(runs, {ENV: ENV_FACTS[ENV]}, max_seeds=20), runs


def test_the_first_paragraph_says_what_is_settled_and_what_stays_open(
    study_report: tuple[ReportResult, list[str]]
) -> None:
    from analysis.report import plain_paragraph

    text = study_report[0].report_path.read_text()
    first = text.split("## In short\n\n")[1].split("\n\n")[0]
    assert text.index("## In short") < text.index("| env | p* (all metrics)")  # before every table
    # Settled at 0.7; the stop at 0.65 is a 'different' by how much, against the margin, and final.
    assert first.startswith("**CartPole-v1**: settled: every tested p from 1 down to p* = 0.7 is equivalent")
    assert re.search(r"At p = 0\.65, five metrics are equivalent with 5 seeds per side; entropy's tail level is "
                     r"different, \+0\.3\d+ \[0\.3\d+, 0\.3\d+\] against 0\.05 either way\. More seeds cannot change "
                     r"this\. The threshold lies in \(0\.65, 0\.7\]\.$", first), first
    # An open stop: the factor with its interval, the margin as a factor, the seeds and runs that would
    # settle it; p = 1 is never called open.
    analysis, _ = _open_analysis()
    env = analysis.envs[ENV]
    assert (env.stop_p, env.stop_metric, env.stop_verdict.value) == (0.9, M.CRITIC_LOSS, "inconclusive")
    words = plain_paragraph(env)
    c = env.verdicts[(0.9, M.CRITIC_LOSS)].deciding
    factor = f"x{np.exp(c.estimate):.3g} [{np.exp(c.ci_low):.3g}, {np.exp(c.ci_high):.3g}] against a factor 1.5"
    assert "nothing below p = 1 is settled yet" in words and factor in words, words
    assert "Open: p = 0.9, where more seeds (there and at p = 1) can move p*" in words
    n = c.seeds_needed.n
    assert f"about {n} seeds per side would settle it" in words and f"{2 * (n - 5)} more runs of 60k env_steps" in words
    assert "Open: p = 1" not in words and "p = 1, 0.9" not in words


def test_numbers_are_written_for_reading_and_ratios_as_factors(study_report: tuple[ReportResult, list[str]]) -> None:
    from analysis.report import readable, steps_text

    assert [readable(x) for x in (1.20013e6, 1.27e-5, 11970.3, 0.4055, 153300, 0.0)] == [
        "1.2M", "0.0000127", "11970", "0.4055", "153k", "0"]
    assert [steps_text(x) for x in (48000, 634880, 1200128, 2.5e9)] == ["48k", "635k", "1.2M", "2.5bn"]
    out = study_report[0].report_path.parent
    texts = [(out / name).read_text() for name in ("report.md", "CartPole-v1_criteria.md")]
    for text in texts:
        assert not re.search(r"\de[+-]\d", text)  # no 1.20013e+06, no 1.27e-05 (run ids are hex)
        assert "log(" not in text and "log ratio" not in text
    # kl and critic_loss (and every variability) as factors: x1.02 [x0.99, x1.05] against x1.5.
    rows = [line for line in texts[1].splitlines() if line.startswith(
        ("| 0.9 | critic_loss | level_tail", "| 0.9 | kl | level_tail", "| 0.9 | entropy | variability_tail"))]
    assert len(rows) == 3
    for row in rows:
        assert re.search(r"\| x[\d.]+ \| \[x[\d.]+, x[\d.]+\] \| x1\.(5|25) \|", row), row


def test_the_baseline_is_never_listed_as_open(empty_db: Path, tmp_path: Path) -> None:
    uri = _copy_store(empty_db, tmp_path)
    log_threshold_study(MlflowClient(tracking_uri=uri), tmp_path, "few", (1.0, 0.75), n_seeds=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = write_report("few", uri, tmp_path / "r")
    text = result.report_path.read_text()
    assert json.loads(result.summary_path.read_text())["envs"][ENV]["open_p"] == [1.0, 0.75]  # waves need both
    assert "- open p (more seeds there, and at p = 1, can change p*): 0.75\n" in text
    assert "Open: p = 0.75, where more seeds (there and at p = 1) can move p*" in text


def _mechanism_runs():  # type: ignore[no-untyped-def]
    from analysis.model import History, RunKey, SeedRun

    rng = np.random.default_rng(3)
    return {RunKey(ENV, p, 0): SeedRun({k: History(*v) for k, v in _histories(rng, p, mechanism=True).items()})
            for p in (1.0, 0.5)}


def test_curves_show_the_six_judged_metrics_first_and_kl_after_before_kl() -> None:
    from analysis.plots import curve_metrics

    shown = curve_metrics(_mechanism_runs(), M.KL_AFTER)
    assert shown[:6] == (M.KL_AFTER, M.ENTROPY, M.EXPLAINED_VARIANCE, M.VALUE_BIAS, M.CRITIC_LOSS, EVAL_RETURN)
    assert shown.index(M.KL_AFTER) < shown.index(M.KL)  # the judged estimate first, the paper's kl after
    assert M.GRAD_NOISE_SCALE not in shown  # the gradient diagnostics are in the tables
    assert curve_metrics(_mechanism_runs(), M.KL)[0] == M.KL  # a study judging kl shows it first


def test_p_colours_stay_apart_for_ten_groups() -> None:
    from analysis.plots import p_colors, p_dash

    def lab(rgb):  # sRGB -> CIELAB (D65)
        c = np.asarray(matplotlib_colors.to_rgb(rgb))
        c = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
        xyz = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]) @ c
        f = np.cbrt(xyz / np.array([0.95047, 1.0, 1.08883]))
        return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])

    ps = (1.0, 0.95, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.6, 0.5)
    colors = p_colors(ps)
    labs = [lab(colors[p]) for p in ps]
    gaps = [np.linalg.norm(a - b) for a, b in itertools.pairwise(labs)]
    assert min(gaps) > 12  # CIELAB distance of neighbours (about 2.3 is just noticeable)
    lightness = [v[0] for v in labs[1:]]
    assert lightness == sorted(lightness)  # sequential: lower p lighter
    assert [p_dash(p, ps) for p in ps[:3]] == ["-", (0, (5, 1.5)), "-"]  # neighbours differ in style too


def test_smoothing_is_light_and_positive_ratio_metrics_get_a_log_axis_and_a_positive_band() -> None:
    from analysis.model import History
    from analysis.plots import log_axis, mean_band, smooth, smooth_width

    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, 1.0, 2000)
    assert smooth_width(2000) == 81 and smooth_width(20) == 1  # short series (evaluations) stay raw
    assert np.std(smooth(noise, 81)) < 0.2 and np.allclose(smooth(np.full(50, 3.0), 9), 3.0)
    # Heavy-tailed positive seeds (critic_loss-like): the arithmetic t band goes below 0, the geometric
    # one (log=True) stays positive and holds the geometric mean.
    steps = np.arange(1, 51) * 100.0
    hs = [History(steps, np.exp(rng.normal(4.0, 1.5)) * np.ones(50)) for _ in range(5)]
    _, _, low, _ = mean_band(hs, 0.9)
    _, gmean, glow, ghigh = mean_band(hs, 0.9, log=True)
    assert low.min() < 0 < glow.min() and np.all(glow < gmean) and np.all(gmean < ghigh)
    assert log_axis(M.CRITIC_LOSS, hs) and not log_axis(M.ENTROPY, hs)
    assert not log_axis(M.CRITIC_LOSS, [*hs, History(steps, np.full(50, -1.0))])


def test_curves_shade_the_judged_windows_draw_the_margins_and_keep_the_suptitle_clear(
    store: tuple[str, Path, str], study_report: tuple[ReportResult, list[str]]
) -> None:
    from analysis.loader import MlflowRunSource, load_runs
    from analysis.plots import curves_figure, margin_lines

    result, _ = study_report
    env = result.analysis.envs[ENV]
    client = MlflowClient(tracking_uri=store[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loaded = load_runs(MlflowRunSource(client, find_experiment(client, "study")), store[2])
    fig = curves_figure(env, loaded.runs, 0.9)
    try:
        fig.canvas.draw()
        axes = {ax.get_title().split(" ")[0]: ax for ax in fig.axes if ax.get_visible() and ax.get_title()}
        assert list(axes)[:6] == [M.KL_AFTER, M.ENTROPY, M.EXPLAINED_VARIANCE, M.VALUE_BIAS, M.CRITIC_LOSS, EVAL_RETURN]
        assert axes[M.CRITIC_LOSS].get_yscale() == "log" and axes[M.ENTROPY].get_yscale() == "linear"
        # The final return's margin: baseline final mean - 0.1 x (final - random), over the final window.
        spec, values = env.criterion_values[(EVAL_RETURN, "final_return")]
        ((_, start, end, ys),) = margin_lines(env, EVAL_RETURN)
        assert (start, end) == (env.windows["final"].start, env.windows["final"].end)
        assert ys == pytest.approx((np.mean(values[1.0]) - spec.margin,))
        drawn = [ln for ln in axes[EVAL_RETURN].lines if ln.get_label() == "margin"]
        assert drawn and drawn[0].get_ydata()[0] == pytest.approx(ys[0])
        assert len(axes[M.ENTROPY].patches) >= 2  # the learning and tail windows
        renderer = fig.canvas.get_renderer()
        title = fig._suptitle.get_window_extent(renderer)
        assert all(not title.overlaps(ax.get_tightbbox(renderer)) for ax in axes.values())
    finally:
        plt.close(fig)


def test_the_verdict_grid_draws_p_star_shows_seeds_and_marks_unadjusted_verdicts(
    study_report: tuple[ReportResult, list[str]]
) -> None:
    import dataclasses

    from analysis.plots import P_STAR_COLOR, grid_cell_text, grid_figure, grid_row_labels, unadjusted

    env = study_report[0].analysis.envs[ENV]

    def p_star_lines(e):  # type: ignore[no-untyped-def]
        fig = grid_figure(e)
        try:
            return [ln.get_ydata()[0] for ln in fig.axes[0].lines
                    if matplotlib_colors.to_hex(ln.get_color()) == P_STAR_COLOR]
        finally:
            plt.close(fig)

    assert p_star_lines(env) == [env.p_values.index(0.7) + 0.5]  # under the p* row, as the legend says
    analysis, _ = _open_analysis()
    assert p_star_lines(analysis.envs[ENV]) == [pytest.approx(-0.57)]  # p* = 1: just above the first row
    assert grid_row_labels(env)[env.p_values.index(0.65)] == "p = 0.65, 5 seeds (stop)"
    v = env.verdicts[(0.65, M.ENTROPY)]
    assert v.verdict.value == "different" and not unadjusted(v)
    assert grid_cell_text(v) == "level_tail\n+" + f"{v.deciding.estimate:.3g} of 0.05\nseeds 5 / 5"
    plain = dataclasses.replace(v, deciding=dataclasses.replace(v.deciding, different_holm=False))
    assert unadjusted(plain) and grid_cell_text(plain).startswith("level_tail (unadjusted)\n")


def test_the_installed_mlflow_ui_writes_a_relative_image_as_text_so_the_logged_report_links_instead() -> None:
    """Why analysis.report.mlflow_links exists, checked on the installed UI bundle: its Markdown renderer
    shows an <img> only for a URL with a scheme and writes any other as the literal '[alt](src)'. If an
    MLflow upgrade drops that rule, this fails: look again whether relative embeds now work."""
    import mlflow

    from analysis.report import mlflow_links

    bundle = Path(mlflow.__file__).parent / "server" / "js" / "build" / "static" / "js"
    rule = re.compile(r'img:\(\{src:(\w),alt:(\w)\}\)=>\{return\(\w=\1\)&&!/\^\[a-z\]\[a-z0-9\+\.-\]\*:/i\.test\(\w\)'
                      r'\?\(0,\w+\.Y\)\("span",\{children:`\[\$\{\2\}\]\(\$\{\1\}\)`\}\)')
    assert any(rule.search(f.read_text(errors="ignore")) for f in bundle.glob("main.*.js"))
    text = "![curves](A_curves.png)\n[every criterion](A_criteria.md) [ui](http://x/y) [top](#/x)"
    linked = mlflow_links(text, "3", "ab" * 16)
    route = "#/experiments/3/runs/" + "ab" * 16 + "/artifacts/"
    assert linked == (f"[curves: open A_curves.png]({route}A_curves.png?workflowType=machine_learning)\n"
                      f"[every criterion]({route}A_criteria.md?workflowType=machine_learning) [ui](http://x/y) "
                      "[top](#/x)")
    # The record layer's form is the UI link study.ui prints, less the UI's address.
    from records.store import ui_artifact_fragment
    from study.ui import run_link

    assert run_link("http://ui:5000", "3", "ab" * 16, "A_curves.png") == "http://ui:5000/" + ui_artifact_fragment(
        "3", "ab" * 16, "A_curves.png")
