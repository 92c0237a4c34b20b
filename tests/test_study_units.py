"""Parts of study.run and study.stages that need no Ray: resumed stage state, the threshold plan check,
best_config.json, the dry run's trial count, the report's MLflow errors, the checkpoint pruner. Real sqlite
MLflow in tmp_path."""

from __future__ import annotations

import json
import math
import pickle
import textwrap
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from records import names as N
from study import run as R
from study import stages as S
from study.stages import tune as tune_stage
from tests.study_helpers import study_context
from study.spec import StudySpec, load_study
from study.state import FAILED, RUNNING, StageState, StudyState, fingerprint
from study.tracking import end_stage_run, new_stage_run

STUDY = """
STUDY = {
    "name": "units", "env_id": "CartPole-v1", "seeds_per_trial": 1,
    "base": {"eval_interval": 1400, "eval_episodes": 1},
    "tune": {"space": {"subsample_fraction": {"choice": [1.0, 0.75]}, "critic_lr": {"choice": [5e-4, 1e-3]}},
             "num_samples": 10, "budget_steps": 2800, "scheduler": {"type": "none"}},
    "threshold": {"p_grid": [1.0, 0.75], "seeds": [0, 1], "budget_steps": 2800},
}
"""


def load(tmp_path: Path, text: str = STUDY) -> StudySpec:
    path = tmp_path / "units_space.py"
    path.write_text(textwrap.dedent(text))
    return load_study(path)


context = study_context


def failed_stage(ctx: S.Context, stage: str, plan: dict, result: dict | None = None) -> str:
    """A stage that ended FAILED in an earlier session: its state and its MLflow stage run."""
    client = MlflowClient(ctx.tracking_uri)
    run_id = new_stage_run(client, ctx.experiment_id, stage, {})
    end_stage_run(client, run_id, "FAILED", error="1 trial failed for good")
    ctx.state.stages[stage] = StageState(FAILED, fingerprint(plan), plan, run_id, result=result or {})
    ctx.save_state()
    return run_id


def test_a_resumed_failed_stage_is_running_in_the_state_and_an_interrupt_ends_its_mlflow_run(tmp_path: Path) -> None:
    spec = load(tmp_path)
    ctx = context(spec, tmp_path, resume=True)
    plan = S.threshold_plan(spec, None)
    run_id = failed_stage(ctx, N.STAGE_THRESHOLD, plan)
    resumed = S._stage_run(ctx, N.STAGE_THRESHOLD, plan, {})
    client = MlflowClient(ctx.tracking_uri)
    assert resumed.mlflow_run_id == run_id and client.get_run(run_id).info.status == "RUNNING"
    assert resumed.status == RUNNING
    assert StudyState.load(ctx.storage, spec.name).stages[N.STAGE_THRESHOLD].status == RUNNING  # saved
    R._mark_interrupted(ctx, (N.STAGE_THRESHOLD,))  # what run_study does on Ctrl-C
    run = client.get_run(run_id)
    assert run.info.status == "KILLED" and run.data.tags[N.TAG_ERROR] == "interrupted; continue with --resume"


def test_run_threshold_refuses_a_plan_the_tune_stage_changed_before_anything_runs(tmp_path: Path) -> None:
    spec = load(tmp_path)
    ctx = context(spec, tmp_path, resume=True)
    before = {"1": {"critic_lr": 1e-3}}
    run_id = failed_stage(ctx, N.STAGE_THRESHOLD, S.threshold_plan(spec, before))
    with pytest.raises(S.PlanChanged, match=r"the threshold stage of study 'units' started with another plan"
                                            r"(.|\n)*critic_lr: 0\.001 -> 0\.0005"):
        S.run_threshold(ctx, {"1": {"critic_lr": 5e-4}})
    # Nothing was reopened: the stage and its MLflow run are as the earlier session left them.
    assert ctx.state.stages[N.STAGE_THRESHOLD].status == FAILED
    assert MlflowClient(ctx.tracking_uri).get_run(run_id).info.status == "FAILED"


def test_best_config_json_is_strict_json_with_null_for_an_unscored_trial(tmp_path: Path) -> None:
    spec = load(tmp_path)
    ctx = context(spec, tmp_path, resume=False)
    ctx.state.stages[N.STAGE_TUNE] = StageState(RUNNING, "f", {}, new_stage_run(
        MlflowClient(ctx.tracking_uri), ctx.experiment_id, N.STAGE_TUNE, {}))
    best = {"1": {"settings": {"critic_lr": 5e-4}, "score": 21.1234567, "env_steps": 2800.0, "trial_id": "a"},
            "0.75": {"settings": {"critic_lr": 1e-3}, "score": -math.inf, "env_steps": 1400.0, "trial_id": "b"}}
    path = S.write_best_config(ctx, best, 4)

    def no_constants(name: str) -> None:
        raise ValueError(f"not JSON: {name}")

    document = json.loads(path.read_text(), parse_constant=no_constants)
    assert document["per_p"]["0.75"]["score"] is None and document["per_p"]["1"]["score"] == 21.123457
    assert document["best"]["p"] == "1"


def test_the_importance_plot_needs_enough_distinct_complete_trials(tmp_path: Path, capsys) -> None:
    """The history is always drawn; the importance only from IMPORTANCE_MIN_TRIALS distinct complete
    trials on (a repeated configuration does not count), with a line saying why it is missing."""
    import optuna

    spec = load(tmp_path)
    ctx = context(spec, tmp_path, resume=False)
    storage = tune_stage._optuna_storage(ctx)
    need = tune_stage.IMPORTANCE_MIN_TRIALS
    for name, trials in (("few", [(1.0, 5e-4)] * need + [(0.75, 1e-3)] * 3), ("enough", None)):
        study = optuna.create_study(study_name=name, storage=storage, direction="maximize",
                                    sampler=optuna.samplers.RandomSampler(seed=0))
        if trials is None:  # distinct settings: lr on a continuous range
            study.optimize(lambda t: t.suggest_float("lr", 1e-4, 1e-2, log=True) + t.suggest_int("epochs", 1, 9),
                           n_trials=need)
        else:
            for fraction, lr in trials:
                study.enqueue_trial({"fraction": fraction, "lr": lr})
            study.optimize(lambda t: t.suggest_float("fraction", 0.5, 1.0) + t.suggest_float("lr", 1e-4, 1e-2),
                           n_trials=len(trials))
        ctx.state.stages[N.STAGE_TUNE] = StageState(RUNNING, "f", {}, "run", result={"optuna_study": name})
        out = tmp_path / name
        out.mkdir()
        paths = S.optuna_plots(ctx, out)
        said = capsys.readouterr().out
        if trials is None:
            assert [p.name for p in paths] == ["optuna_history.png", "optuna_importance.png"], said
        else:
            assert [p.name for p in paths] == ["optuna_history.png"]
            assert "[tune] no optuna_importance.png: 2 distinct complete trial(s); the importance" in said
            assert f"needs at least {need}" in said
        assert all(p.stat().st_size > 1000 for p in paths)


def test_the_dry_run_counts_an_enumerated_space_once(tmp_path: Path) -> None:
    spec = load(tmp_path)
    assert spec.tune is not None and spec.tune.space_size == 4 < spec.tune.num_samples
    tune_plan = R.plan(spec, ("tune",))[0]
    assert tune_plan.trials == S.tune_trials(spec.tune) == 4 and tune_plan.seed_runs == 4
    assert tune_plan.max_env_steps == 4 * 2800
    sampled = load(tmp_path, STUDY.replace('"num_samples": 10', '"num_samples": 3'))
    assert R.plan(sampled, ("tune",))[0].trials == 3  # a sample of 3 of the 4 configurations
    # The plan says which search really runs: a grid uses no Optuna, though "search" defaults to optuna.
    assert spec.tune.search == "optuna"
    assert any(n.startswith("search grid: each of the 4 configurations once") for n in tune_plan.notes)
    assert not any("optuna" in n and "would apply" not in n for n in tune_plan.notes)
    assert any(n.startswith("search optuna TPE (seed 0)") for n in R.plan(sampled, ("tune",))[0].notes)
    randomly = load(tmp_path, STUDY.replace('"num_samples": 10', '"num_samples": 3, "search": {"type": "random"}'))
    from study.stages.tune import search_used

    assert search_used(randomly.tune) == "random (seed 0)"


def test_an_mlflow_error_in_the_report_is_one_warning_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed once the block ends: nothing listens there
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "5")
    R._report(load(tmp_path), f"http://127.0.0.1:{port}")
    err = capsys.readouterr().err
    assert err.startswith(f"warning: no threshold report: MLflow at http://127.0.0.1:{port}: "), err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_the_checkpoint_pruner_deletes_only_checkpoints_no_saved_state_can_name(tmp_path: Path) -> None:
    from types import SimpleNamespace

    from ray import tune

    from study.callbacks import CheckpointPruner

    def checkpoint(i: int) -> tune.Checkpoint:
        folder = tmp_path / f"checkpoint_{i:06d}"
        folder.mkdir()
        (folder / "state.pt").write_bytes(b"x")
        return tune.Checkpoint.from_directory(str(folder))

    trial = SimpleNamespace(trial_id="t0")
    settled = CheckpointPruner(keep=2, settle_s=0.0)  # every newer checkpoint counts as saved at once
    for i in range(5):
        settled.on_checkpoint(iteration=i, trials=[trial], trial=trial, checkpoint=checkpoint(i))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint_000003", "checkpoint_000004"]

    fresh = CheckpointPruner(keep=2, settle_s=3600.0)  # nothing newer has settled: nothing is deleted
    for i in range(5, 9):
        fresh.on_checkpoint(iteration=i, trials=[trial], trial=trial, checkpoint=checkpoint(i))
    assert len(list(tmp_path.iterdir())) == 6
    assert pickle.loads(pickle.dumps(fresh))._registered == {}  # a restored driver prunes only its own


def test_the_tune_grid_starts_its_costliest_configurations_and_a_tie_goes_to_the_cheapest() -> None:
    from types import SimpleNamespace

    grid = [{"d_model": d, "update_epochs": e} for e in (1, 2, 4) for d in (64, 128, 256)]
    order = [(c["d_model"], c["update_epochs"]) for c in S.costly_first(grid, {"d_model": 128, "update_epochs": 1})]
    assert order[0] == (256, 4) and order[-1] == (64, 1) and len(set(order)) == 9
    costs = [S.config_cost({"d_model": d, "update_epochs": e}) for d, e in order]
    assert costs == sorted(costs, reverse=True)  # longest first: the stage's last trials are its cheapest
    # Without d_model in the grid the base's width counts the same for all: epochs decide.
    assert [c["update_epochs"] for c in S.costly_first([{"update_epochs": e} for e in (1, 4, 2)],
                                                       {"d_model": 64})] == [4, 2, 1]
    # Three configurations at CartPole's cap: the cheapest wins, in whatever order they ran.
    results = [SimpleNamespace(config={"subsample_fraction": 1.0, "d_model": d, "update_epochs": e},
                               metrics={"score": 500.0, "env_steps": 250_600, "trial_id": f"t{d}{e}"})
               for d, e in ((256, 4), (64, 1), (128, 2))]
    for ordered in (results, results[::-1]):
        assert S.best_per_p(ordered, ("d_model", "update_epochs"))["1"]["settings"] == {"d_model": 64, "update_epochs": 1}
    # A better score still beats a cheaper configuration.
    results[0].metrics["score"] = 500.5
    assert S.best_per_p(results, ("d_model", "update_epochs"))["1"]["settings"]["d_model"] == 256


ARMS_STUDY = """
STUDY = {
    "name": "cells", "env_id": "CartPole-v1", "seeds_per_trial": 2,
    "threshold": {"p_grid": [1.0, 0.75], "seeds": [0, 1], "budget_steps": 2800,
                  "arms": ["subsample", "steps_matched", "resampled"], "arm_p_grid": [0.75]},
}
"""


def test_a_recovered_wave_finds_each_control_arm_under_its_own_cell(tmp_path: Path) -> None:
    """Every (cell, seed) complete but one resampled seed: only that one is to run again, and no complete
    run is deleted (a resampled run read as the subsample cell made it a duplicate, deleted one of the two
    and ran the resampled cell again, over and over)."""
    spec = load(tmp_path, ARMS_STUDY)
    ctx = study_context(spec, tmp_path, resume=True)
    client = MlflowClient(ctx.tracking_uri)
    stage = client.create_run(ctx.experiment_id, tags={N.TAG_ROLE: N.ROLE_STAGE, N.TAG_STAGE: N.STAGE_THRESHOLD})
    cells = spec.threshold.cells([1.0, 0.75])
    assert len(cells) == 4  # p = 1, p = 0.75 and its two controls
    made = []
    for cell in cells:
        for seed in (0, 1):
            method = cell.get("method") or ("vanilla" if cell["subsample_fraction"] == 1 else "subsample")
            complete = not (method == "resampled" and seed == 1)
            run = client.create_run(ctx.experiment_id, tags={
                N.TAG_ROLE: N.ROLE_TRIAL, N.TAG_STAGE: N.STAGE_THRESHOLD, N.TAG_PARENT: stage.info.run_id,
                N.TAG_P: f"{cell['subsample_fraction']:g}", N.TAG_METHOD: method, N.TAG_SEED: str(seed),
                **({N.TAG_TRIAL_STATUS: N.STATUS_COMPLETED} if complete else {})})
            client.log_param(run.info.run_id, "rollout_steps", 1400)
            client.log_param(run.info.run_id, "total_steps", 2800)
            for step in (1400, 2800) if complete else (1400,):
                client.log_metric(run.info.run_id, "env_steps", step, step=step)
            client.set_terminated(run.info.run_id, "FINISHED" if complete else "KILLED")
            made.append((run.info.run_id, complete))
    state = StageState(status=RUNNING, fingerprint="", plan={}, mlflow_run_id=stage.info.run_id)
    todo = S.missing_threshold_trials(ctx, state, [1.0, 0.75], [0, 1])
    assert todo == [{"cells": [{"subsample_fraction": 0.75, "method": "resampled"}], "seeds": [1]}]
    lifecycle = {run_id: client.get_run(run_id).info.lifecycle_stage for run_id, _ in made}
    assert [lifecycle[r] for r, complete in made if complete] == ["active"] * 7
    assert [lifecycle[r] for r, complete in made if not complete] == ["deleted"]  # the incomplete one only
