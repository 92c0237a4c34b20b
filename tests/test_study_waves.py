"""The threshold stage's seed waves with trials that fail for good: --resume retries them, the stage's
summary covers every wave, an analysis that cannot run between waves stops the waves with one warning.

Real Ray (two CPUs, in this process), real sqlite MLflow in tmp_path; the trials fail because their real
environment (tests.flaky_env) raises while a flag file exists.
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

import study.run  # noqa: F401 - its Tune environment settings (no CSV/TensorBoard loggers, quiet output)
from records import names as N
from study import stages as S
from study.spec import StudySpec, load_study
from study.state import FAILED, FINISHED, StudyState
from tests.flaky_env import ENV_ID, FLAG_VARIABLE
from tests.study_helpers import ROOT, study_context

BUDGET = 2800  # 2 CartPole updates per seed


@pytest.fixture(scope="module")
def flag(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A local Ray whose workers see the flaky environment's flag file (absent at first)."""
    import ray

    from study.ray_setup import init_ray

    path = tmp_path_factory.mktemp("flag") / "fail"
    saved = {k: os.environ.get(k) for k in (FLAG_VARIABLE, "PYTHONPATH")}
    os.environ[FLAG_VARIABLE] = str(path)  # before Ray starts: its workers inherit the environment
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), saved["PYTHONPATH"]]))
    init_ray(None, 2)
    yield path
    ray.shutdown()
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


def load(tmp_path: Path, name: str) -> StudySpec:
    path = tmp_path / f"{name}_space.py"
    path.write_text(textwrap.dedent(f"""
        STUDY = {{
            "name": "{name}", "env_id": "{ENV_ID}", "preset": None, "seeds_per_trial": 2, "max_failures": 0,
            "report_every_steps": 0, "base": {{"eval_interval": 1400, "eval_episodes": 1}},
            "threshold": {{"p_grid": [1.0, 0.75], "seeds": {{"initial": 2, "step": 2, "max": 4}},
                           "budget_steps": {BUDGET}}},
        }}
    """))
    return load_study(path)


context = study_context


def test_a_failed_wave_is_retried_on_resume_and_the_summary_counts_every_wave(flag: Path, tmp_path: Path) -> None:
    spec = load(tmp_path, "retry")
    ctx = context(spec, tmp_path, resume=False)

    def fail_wave_2(k: int) -> list[float]:
        flag.touch()  # every trial of wave 2 fails for good (max_failures 0)
        return [1.0]

    first = S.run_threshold(ctx, None, fail_wave_2)
    assert len(first.failed) == 1 and "(p=1, seeds [2, 3]): " in first.failed[0], first.failed
    waves = StudyState.load(ctx.storage, "retry").stages[N.STAGE_THRESHOLD].waves
    assert [w.status for w in waves] == [FAILED if w.failed else FINISHED for w in waves] == [FINISHED, FAILED]

    flag.unlink()
    ctx = context(spec, tmp_path, resume=True)
    again = S.run_threshold(ctx, None, lambda k: pytest.fail("no wave is added after the last look"))
    assert again.failed == []
    stage = StudyState.load(ctx.storage, "retry").stages[N.STAGE_THRESHOLD]
    assert stage.status == FINISHED and stage.failed_trials == [] and [w.status for w in stage.waves] == [FINISHED] * 2
    client = MlflowClient(ctx.tracking_uri)
    run = client.get_run(stage.mlflow_run_id)
    assert run.info.status == "FINISHED"
    # Both waves: 2 trials of wave 1 (p = 1, 0.75; seeds 0-1) and the retried one of wave 2 (p = 1, seeds 2-3).
    assert run.data.metrics["trials"] == 3 and run.data.metrics["seed_runs"] == 6
    assert run.data.metrics["env_steps"] == 6 * BUDGET and run.data.metrics["failed_trials"] == 0
    seeds = client.search_runs([ctx.experiment_id], f"tags.{N.TAG_ROLE} = '{N.ROLE_TRIAL}'")
    assert sorted((r.data.tags[N.TAG_P], r.data.tags[N.TAG_SEED], r.data.tags[N.TAG_TRIAL_STATUS]) for r in seeds) == [
        ("0.75", "0", "completed"), ("0.75", "1", "completed"),
        ("1", "0", "completed"), ("1", "1", "completed"), ("1", "2", "completed"), ("1", "3", "completed")]


def test_an_analysis_error_between_waves_stops_the_waves_with_one_warning(
    flag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = load(tmp_path, "noanalysis")
    ctx = context(spec, tmp_path, resume=False)
    flag.touch()  # every trial of wave 1 fails for good: nothing to analyse before wave 2
    try:
        outcome = S.run_threshold(ctx, None)  # the default: the analysis of the runs so far
    finally:
        flag.unlink()
    assert len(outcome.failed) == 2
    out = capsys.readouterr().out
    warning = [line for line in out.splitlines() if "warning" in line]
    assert len(warning) == 1 and warning[0].startswith("[threshold] warning: no analysis before wave 2 ("), out
    assert "no more waves are added" in warning[0] and "wave 2:" not in out
    stage = StudyState.load(ctx.storage, "noanalysis").stages[N.STAGE_THRESHOLD]
    assert stage.status == FAILED and len(stage.waves) == 1 and len(stage.failed_trials) == 2


def test_random_search_proposes_the_same_configurations_for_the_same_seed(flag: Path, tmp_path: Path) -> None:
    """What a Tuner run with the seeded generator proposes (one fit, its four trials in one reused actor) is
    what the generator alone proposes for that seed, again for the same seed, and not for another."""
    from ray import tune

    space = {"lr": tune.loguniform(1e-5, 1e-2), "epochs": tune.randint(1, 9)}

    def trainable(config: dict) -> None:
        tune.report({"score": config["lr"]})

    def generated(seed: int) -> list[tuple[float, int]]:
        search = S.random_search(seed)
        search.add_configurations({"proposals": {"run": trainable, "config": space, "num_samples": 4}})
        out = []
        while (trial := search.next_trial()) is not None:
            out.append((trial.config["lr"], trial.config["epochs"]))
        return sorted(out)

    tuner = tune.Tuner(tune.with_resources(trainable, {"cpu": 2}), param_space=space,
                       tune_config=tune.TuneConfig(search_alg=S.random_search(3), num_samples=4, reuse_actors=True),
                       run_config=tune.RunConfig(name="a", storage_path=str(tmp_path), verbose=0))
    fitted = sorted((r.config["lr"], r.config["epochs"]) for r in tuner.fit())
    assert len(set(fitted)) == 4
    assert generated(3) == fitted and generated(3) == fitted and generated(4) != fitted


def extendable(tmp_path: Path, name: str, most: int, budget: int = BUDGET, initial: int = 2) -> StudySpec:
    path = tmp_path / f"{name}_space.py"  # the same file, edited: what a user does to extend a study
    path.write_text(textwrap.dedent(f"""
        STUDY = {{
            "name": "{name}", "env_id": "{ENV_ID}", "preset": None, "seeds_per_trial": 2, "max_failures": 0,
            "report_every_steps": 0, "base": {{"eval_interval": 1400, "eval_episodes": 1}},
            "threshold": {{"p_grid": [1.0, 0.75], "seeds": {{"initial": {initial}, "step": 2, "max": {most}}},
                           "budget_steps": {budget}}},
        }}
    """))
    return load_study(path)


def test_a_finished_stage_is_extended_with_its_waves_kept_and_the_new_plan_recorded(flag: Path, tmp_path: Path) -> None:
    from analysis.loader import recorded_settings
    from study.state import fingerprint

    ctx = context(extendable(tmp_path, "grow", 2), tmp_path, resume=False)
    assert S.run_threshold(ctx, None, lambda k: pytest.fail("a one-look plan adds no wave")).failed == []
    first = StudyState.load(ctx.storage, "grow").stages[N.STAGE_THRESHOLD]
    assert first.status == FINISHED and len(first.waves) == 1

    grown = extendable(tmp_path, "grow", 4)
    plan = S.threshold_plan(grown, None)
    # A plain --resume refuses the grown plan and names --extend; a changed trial budget is no extension.
    with pytest.raises(S.PlanChanged, match="add --extend"):
        S.check_resumable(context(grown, tmp_path, resume=True), N.STAGE_THRESHOLD, plan)
    for other, why in ((extendable(tmp_path, "grow", 4, budget=2 * BUDGET), "what its trials run changed"),
                       (extendable(tmp_path, "grow", 6, initial=4), "the first wave's seeds changed")):
        ctx = context(other, tmp_path, resume=True)
        ctx.extend = True
        with pytest.raises(S.PlanChanged, match=why):
            S.check_resumable(ctx, N.STAGE_THRESHOLD, S.threshold_plan(other, None))

    ctx = context(extendable(tmp_path, "grow", 4), tmp_path, resume=True)
    ctx.extend = True
    asked: list[int] = []
    outcome = S.run_threshold(ctx, None, lambda k: asked.append(k) or [1.0, 0.75])
    assert outcome.failed == [] and asked == [1]  # wave 1 kept, wave 2 (0-based 1) added
    stage = StudyState.load(ctx.storage, "grow").stages[N.STAGE_THRESHOLD]
    assert stage.status == FINISHED and [w.status for w in stage.waves] == [FINISHED] * 2
    assert stage.mlflow_run_id == first.mlflow_run_id and stage.fingerprint == fingerprint(plan) != first.fingerprint
    client = MlflowClient(ctx.tracking_uri)
    run = client.get_run(stage.mlflow_run_id)
    import json

    (entry,) = json.loads(run.data.tags[N.TAG_EXTENSIONS])
    assert entry == {"after_wave": 1, "seeds": [2, 2, 4], "max_seeds": 4, "looks": 2, "fingerprint": fingerprint(plan)}
    assert run.data.params[N.PARAM_LOOKS] == "1"  # the params keep the starting plan; the analysis takes the tag
    settings = recorded_settings(client, "grow")
    assert (settings.looks, settings.max_seeds) == (2, 4)
    seeds = client.search_runs([ctx.experiment_id], f"tags.{N.TAG_ROLE} = '{N.ROLE_TRIAL}'")
    assert sorted((r.data.tags[N.TAG_P], int(r.data.tags[N.TAG_SEED])) for r in seeds) == sorted(
        [(p, s) for p in ("1", "0.75") for s in range(4)])
    # The extended stage's state, mirrored to MLflow, is what a resume from MLflow alone recovers.
    from study.stages.recovery import recorded_fingerprints

    assert stage.fingerprint in recorded_fingerprints(run)


def test_the_suite_s_local_ray_is_lean_and_ray_is_left_unpatched(flag: Path) -> None:
    """STUDY_RAY_LEAN=1 (tests/conftest.py): the local Ray these tests (waves above) run on has its GCS,
    raylet and agents but no autoscaler monitor, log monitor or dashboard API server, its raylet was told
    to prestart no idle workers, and Ray's own RayParams, Node and start_ray_process are what they were
    once ray.init returned (the patch was for that call only)."""
    import ray
    from ray._private import node as ray_node
    from ray._private import parameter as ray_parameter
    from ray._private import services as ray_services

    from study import ray_setup

    assert os.environ.get(ray_setup.LEAN_ENV) == "1"
    started = set(ray._private.worker._global_node.all_processes)
    assert {"gcs_server", "raylet"} <= started, started
    assert not started & {"monitor", "log_monitor", "dashboard"}, started
    assert ray_parameter.RayParams.__init__.__module__ == ray_parameter.__name__
    assert ray_node.Node.start_api_server.__module__ == ray_node.__name__
    assert ray_parameter.RayParams().include_log_monitor is None  # Ray's default again
    assert ray_services.start_ray_process.__module__ == ray_services.__name__
    (raylet,) = ray._private.worker._global_node.all_processes["raylet"]
    command = Path(f"/proc/{raylet.process.pid}/cmdline").read_bytes().decode().split("\0")
    flags = [a for a in command if a.startswith(ray_setup.PRESTART_FLAG)]
    assert flags == [ray_setup.PRESTART_NONE], flags
