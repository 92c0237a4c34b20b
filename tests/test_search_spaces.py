"""Every search-space file loads, validates and yields its planned trials; bad files fail before Ray."""

import json
import re
import textwrap
from pathlib import Path

import pytest

from study.run import plan
from study.spec import SpecError, load_study, smoke_variant
from study.stages.tune import enumerates
from tests.study_helpers import ROOT, run_study

FILES = sorted(p for p in (ROOT / "search_spaces").glob("*.py") if p.name != "__init__.py")
ENVS = {"cartpole": "CartPole-v1", "acrobot": "Acrobot-v1", "lunarlander": "LunarLander-v3",
        "halfcheetah": "HalfCheetah-v5", "hopper": "Hopper-v5"}


def test_the_five_paper_environments_have_a_file() -> None:
    assert sorted(p.stem for p in FILES) == sorted(ENVS)


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_file_loads_and_plans(path: Path) -> None:
    spec = load_study(path)
    assert spec.env_id == ENVS[path.stem] and spec.warnings == ()
    assert {"subsample_fraction", "update_epochs", "d_model"} <= set(spec.tune.space)
    assert spec.tune.scheduler == "asha" and spec.tune.search == "optuna"
    stages = {p.stage: p for p in plan(spec, spec.stages)}
    assert stages["tune"].trials == spec.tune.num_samples
    # The default threshold settings use only the tune stage's best at p = 1: the tune stage tunes p = 1
    # alone, as a grid (each configuration once), and costs at most the threshold stage's first wave.
    assert spec.tune.space["subsample_fraction"].values == (1.0,) and enumerates(spec.tune)
    first_wave = stages["threshold"].seed_runs * stages["threshold"].budget_steps
    assert stages["tune"].max_env_steps <= first_wave
    # The defaults: the grid of 8 p, 5 seeds each in one seed-batched trial, waves of 5 up to 20, and the
    # two mechanism controls at p = 0.75 and 0.5 (4 more cells); the diagnostics every 4th update.
    assert stages["threshold"].trials == 12 and stages["threshold"].seed_runs == 12 * 5
    assert spec.threshold.arms == ("subsample", "steps_matched", "resampled")
    assert spec.threshold.control_ps == (0.75, 0.5)
    config = spec.base_config()
    assert config.gradient_diagnostics and config.gradient_diagnostics_every == 4
    assert spec.threshold.p_grid == (1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5)
    assert spec.threshold.settings == "baseline"
    seeds = spec.threshold.seeds
    assert (seeds.initial, seeds.step) == (5, 5) and seeds.max > 20 and seeds.looks == 1 + (seeds.max - 5) // 5
    # A budget on the whole stage, stated in the file: at least the committed study's threshold env steps
    # (its extension fits it) and at most twice them; the max leaves the budget, not the count, to stop it.
    import json

    committed = next(s["env_steps"] for s in json.loads((ROOT / "results" / path.stem / "record.json")
                                                          .read_text())["stages"] if s["stage"] == "threshold")
    budget = spec.threshold.budget.env_steps
    assert committed < budget <= 2 * committed and "budget" in (spec.path.read_text().split('"""')[1])
    per_seed = committed / 90  # the committed studies: 90 seed runs each
    assert (seeds.max - 5) * 3 * per_seed > budget - committed  # p = 0.75 with its controls to max: past it
    # Budgets come from the preset: the threshold stage its whole budget, a tune trial half of it.
    assert spec.threshold.budget_steps == spec.base_config().total_steps == 2 * spec.tune.budget_steps
    smoke = smoke_variant(spec)
    assert smoke.tune.num_samples == 4 and smoke.threshold.num_trials == 4
    assert smoke.tune.budget_steps == 3 * spec.rollout_steps()


def write(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "my_search_space.py"  # not study.py: it would shadow the package
    path.write_text(textwrap.dedent(body))
    return path


GOOD = """
STUDY = {
    "name": "demo", "env_id": "CartPole-v1",
    "tune": {"space": {SPACE}, "num_samples": 2, "budget_steps": 2800},
    "threshold": {"p_grid": GRID, "seeds": [0, 1], "budget_steps": 2800},
}
"""


def variant(space: str = '"subsample_fraction": {"choice": [1.0, 0.75]}', grid: str = "[1.0, 0.75]") -> str:
    return GOOD.replace("SPACE", space).replace("GRID", grid)


@pytest.mark.parametrize(("body", "message"), [
    (variant(space='"subsample_fractoin": {"choice": [1.0]}'),
     "tune: space: unknown config key 'subsample_fractoin'; did you mean 'subsample_fraction'"),
    (variant(grid="[0.75, 0.5]"), "p_grid must include 1.0"),
    (GOOD.replace("[0, 1]", "{'initial': 3, 'step': 2}").replace("SPACE", '"d_model": {"choice": [64]}').replace(
        "GRID", "[1.0]"), r"threshold.seeds: initial=3 must be a multiple of seeds_per_trial=5"),
    (variant().replace('"threshold": {', '"threshold": {"settings": "tuned", '),
     "settings='tuned' is not allowed: one of baseline, paper_table, per_p"),
    (variant(grid="[1.0, 1.5]"), r"p_grid: 1.5 is not a fraction in \(0, 1\]"),
    (variant(space='"actor_lr": {"logunifrom": [1e-5, 1e-3]}'), "unknown domain 'logunifrom'; did you mean 'loguniform'"),
    (variant(space='"subsample_fraction": {"choice": [1.0, 0.01]}'),
     r"tune.space.subsample_fraction=0.01: floor\(subsample_fraction \* rollout_steps\) = floor\(0.01 \* 1400\) = 14 is smaller than minibatch_size=96"),
    (variant(space='"actor_lr": {"loguniform": [0, 1e-3]}'), "loguniform needs low > 0"),
    (GOOD.replace('"num_samples": 2', '"num_sampels": 2').replace("SPACE", '"d_model": {"choice": [64]}').replace("GRID", "[1.0]"),
     "tune: unknown key 'num_sampels'; did you mean 'num_samples'"),
    ("STUDY = {'name': 'x', 'env_id': 'CartPole-v1'}", "has neither a 'tune' nor a 'threshold' stage"),
    ("X = 1", "defines no STUDY dict"),
    (variant().replace('"budget_steps": 2800}', '"budget_steps": 2800, "budget": {"env_steps": 0}}'),
     r"threshold.budget: env_steps=0 is not allowed: a number of env steps > 0"),
    (variant().replace('"budget_steps": 2800}', '"budget_steps": 2800, "budget": {"hours": -1}}'),
     r"threshold.budget: hours=-1 is not allowed: a number of hours > 0"),
    (variant().replace('"budget_steps": 2800}', '"budget_steps": 2800, "budget": {"env_step": 1e6}}'),
     r"threshold.budget: unknown key 'env_step'; did you mean 'env_steps'"),
    (variant().replace('"budget_steps": 2800}', '"budget_steps": 2800, "budget": 1e6}'),
     r"budget=1000000.0 is not allowed: \{'env_steps': N\} and/or \{'hours': H\}"),
    # The first wave always runs: 2 p x 2 seeds x 2800 env steps = 11200.
    (variant().replace('"budget_steps": 2800}', '"budget_steps": 2800, "budget": {"env_steps": 11199}}'),
     r"env_steps=11199 is not allowed: at least the first wave's 11.2k \(11200 env steps: 2 cells x 2 seeds"),
    (GOOD.replace('"name": "demo",', '"name": "demo", "report_every_steps": -5,').replace(
        "SPACE", '"d_model": {"choice": [64]}').replace("GRID", "[1.0]"),
     r"report_every_steps=-5 is not allowed: an integer >= 0 \(env steps per Tune report; 0: every update\)"),
    ("STUDY = {'name': 'x', 'env_id': 'CartPole-v1', 'preset': 'paper', 'base': {'clip': 0.1},"
     " 'threshold': {'p_grid': [1.0], 'seeds': [0], 'budget_steps': 2800}}",
     "base: unknown config key 'clip'; did you mean 'clip_coef'"),
])
def test_bad_files_name_the_problem(tmp_path: Path, body: str, message: str) -> None:
    with pytest.raises(SpecError, match=message):
        load_study(write(tmp_path, body))


def test_report_interval_defaults_to_a_fiftieth_of_the_budget(tmp_path: Path) -> None:
    spec = load_study(ROOT / "search_spaces" / "cartpole.py")
    assert spec.report_every_steps is None
    assert spec.report_steps(500_000) == 10_000 and spec.report_steps(2800) == 56  # the trainable: 8 updates, 1
    assert "a Tune report every 8 update(s) (11.2k env steps), a checkpoint every 3 report(s)" in plan(
        spec, ("threshold",))[0].notes
    fixed = load_study(write(tmp_path, variant().replace('"name": "demo",', '"name": "demo", "report_every_steps": 0,')))
    assert fixed.report_steps(500_000) == 0  # every update
    assert smoke_variant(fixed).report_every_steps is None


def test_cli_reports_file_errors_before_ray_starts(tmp_path: Path) -> None:
    path = write(tmp_path, variant(grid="[0.9]"))
    result = run_study(str(path), cwd=tmp_path, timeout=120)
    assert result.returncode == 2 and "p_grid must include 1.0" in result.stderr
    assert "Traceback" not in result.stderr and "Ray" not in result.stdout + result.stderr
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "ray_results").exists()


def test_dry_run_prints_the_plan_without_starting_anything(tmp_path: Path) -> None:
    result = run_study(str(ROOT / "search_spaces" / "hopper.py"), "--dry-run", cwd=tmp_path, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "stage tune: 12 trials (60 seed runs) x up to 600k env steps = at most 36M env steps" in result.stdout
    # At most the stage's budget (180M in the file), not every wave of every p (12 cells x 30 seeds x 1.2M).
    assert "stage threshold: 12 trials (60 seed runs) x up to 1.2M env steps = at most 180M env steps" in result.stdout
    assert "budget: 180M env steps for the whole stage (the first wave 72M); no wave starts that would pass it" in result.stdout
    assert "with the steps_matched and resampled control(s) at p = 0.75, 0.5" in result.stdout
    assert "rough estimate: one trial of 5 seed(s) trains Hopper-v5 at" in result.stdout
    assert "whole study: about" in result.stdout
    # The committed studies' real / estimate ratios correct it (results/*/record.json).
    assert "corrected by the real / estimate ratios of the committed studies (" in result.stdout
    # Each tune configuration at its own modelled rate; the threshold stage up to the costliest one's.
    assert "rate model: seconds per env step = " in result.stdout
    # Hopper's base (the paper's 10 epochs, d_model 128) is its space's costliest: no longer threshold stage.
    assert "costliest configuration" not in result.stdout
    # The power plan from the committed Hopper-v5 study, priced at the rate its record measured (the figures
    # move when the committed study is extended, so they are read from its record, not written here).
    # Named from the repository root, so that a saved dry run names no folder outside it.
    assert "power plan from the committed study results/hopper/summary.json: " in result.stdout
    record = json.loads((ROOT / "results" / "hopper" / "record.json").read_text())
    stage = next(st for st in record["stages"] if st["stage"] == "threshold")
    rate = stage["env_steps"] / stage["wall_time_s"]
    assert f"rate: {rate:,.0f} env steps/s, measured over the threshold stage of results/hopper/record.json" in result.stdout
    alone = re.search(r"the paper's p = 0\.75 alone: (\d+) seed runs, ([\d.]+)M env steps, ([\d.]+) h here "
                      r"\((within|past) the budget\)", result.stdout)
    assert alone, result.stdout
    runs, steps, hours = int(alone.group(1)), float(alone.group(2)) * 1e6, float(alone.group(3))
    assert steps == pytest.approx(runs * 1.2e6) and hours == pytest.approx(steps / rate / 3600, rel=0.05, abs=0.01)
    # What the stage has spent: the committed study's finished threshold seed runs (at most the record's
    # env steps, which count a wave's runs still running when it was collected too).
    spent = re.search(r"spent so far ([\d.]+)M", result.stdout)
    assert spent and 0.9 * stage["env_steps"] <= float(spent.group(1)) * 1e6 <= stage["env_steps"] + 1e6
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "ray_results").exists()


def test_command_line_overrides_are_checked_like_the_file(tmp_path: Path) -> None:
    path = write(tmp_path, variant())
    spec = load_study(path, {"budget_steps": 4200, "p_grid": [1.0, 0.5], "seeds": [0, 1, 2], "name": "other",
                             "num_samples": 3})
    assert (spec.name, spec.tune.budget_steps, spec.threshold.budget_steps) == ("other", 4200, 4200)
    assert spec.threshold.p_grid == (1.0, 0.5) and spec.threshold.seeds.fixed == (0, 1, 2)
    assert spec.tune.num_samples == 3
    only = load_study(path, {"budget_steps": 4200}, stages=("threshold",))
    assert (only.tune.budget_steps, only.threshold.budget_steps) == (2800, 4200)
    with pytest.raises(SpecError, match=r"^--p-grid: p_grid must include 1.0"):
        load_study(path, {"p_grid": [0.5]})
    with pytest.raises(SpecError, match=r"^--budget-steps: budget_steps=5 is not allowed: at least one rollout"):
        load_study(path, {"budget_steps": 5})
    result = run_study(str(path), "--num-samples", "0", "--dry-run", cwd=tmp_path, timeout=120)
    assert result.returncode == 2 and "error: --num-samples: num_samples=0 is not allowed: an integer >= 1" in result.stderr
    result = run_study(str(path), "--num-cpus", "0", cwd=tmp_path, timeout=120)
    assert result.returncode == 2 and "argument --num-cpus: expected an integer >= 1, got 0" in result.stderr


@pytest.mark.parametrize(("body", "message"), [
    ("import sys\nsys.exit(3)\n", r"the file called sys.exit\(3\); a study file only defines STUDY"),
])
def test_a_study_file_cannot_end_the_runner(tmp_path: Path, body: str, message: str) -> None:
    with pytest.raises(SpecError, match=message):
        load_study(write(tmp_path, body))
    with pytest.raises(SpecError, match="is a directory"):
        load_study(tmp_path)


def test_without_a_preset_the_method_follows_p(tmp_path: Path) -> None:
    from study.stages import threshold_plan
    from trainables.trial_config import resolve_config

    body = variant().replace('"env_id": "CartPole-v1",', '"env_id": "CartPole-v1", "preset": None,')
    spec = load_study(write(tmp_path, body))
    assert spec.preset is None and spec.threshold.p_grid == (1.0, 0.75)
    # The configs the threshold trials run (their plan's): vanilla PPO at p = 1, Method 3 below it.
    configs = threshold_plan(spec, None)["configs"]
    assert {cell: config["method"] for cell, config in configs.items()} == {"p=1": "vanilla", "p=0.75": "subsample"}
    # A tune trial that samples p from the space resolves its method the same way.
    for p, method in ((1.0, "vanilla"), (0.75, "subsample")):
        assert resolve_config({**spec.base_params(), "subsample_fraction": p}).method == method


def test_the_steps_matched_arm_runs_beside_every_p_below_one(tmp_path: Path) -> None:
    spec = load_study(write(tmp_path, variant(grid="[1.0, 0.75, 0.5]").replace(
        '"threshold": {', '"threshold": {"arms": ["subsample", "steps_matched"], ')))
    assert spec.threshold.cells(spec.threshold.p_grid) == [
        {"subsample_fraction": 1.0}, {"subsample_fraction": 0.75}, {"subsample_fraction": 0.5},
        {"subsample_fraction": 0.75, "method": "steps_matched"}, {"subsample_fraction": 0.5, "method": "steps_matched"}]
    assert spec.threshold.num_trials == 5 * 2  # five cells x two seeds
    with pytest.raises(SpecError, match="arms=.*is not allowed: a list of subsample, steps_matched, resampled that "
                                        "includes subsample"):
        load_study(write(tmp_path, variant().replace('"threshold": {', '"threshold": {"arms": ["steps_matched"], ')))


def test_the_resampled_arm_runs_beside_every_p_below_one(tmp_path: Path) -> None:
    spec = load_study(write(tmp_path, variant(grid="[1.0, 0.75]").replace(
        '"threshold": {', '"threshold": {"arms": ["subsample", "steps_matched", "resampled"], ')))
    assert spec.threshold.cells(spec.threshold.p_grid) == [
        {"subsample_fraction": 1.0}, {"subsample_fraction": 0.75},
        {"subsample_fraction": 0.75, "method": "steps_matched"}, {"subsample_fraction": 0.75, "method": "resampled"}]
    with pytest.raises(SpecError, match="arms=.*is not allowed"):
        load_study(write(tmp_path, variant().replace('"threshold": {', '"threshold": {"arms": ["subsample", "resample"], ')))


def test_the_controls_run_only_at_arm_p_grid_when_given(tmp_path: Path) -> None:
    arms = '"threshold": {"arms": ["subsample", "steps_matched", "resampled"], "arm_p_grid": [0.5], '
    spec = load_study(write(tmp_path, variant(grid="[1.0, 0.75, 0.5]").replace('"threshold": {', arms)))
    assert spec.threshold.control_ps == (0.5,)
    assert spec.threshold.cells(spec.threshold.p_grid) == [
        {"subsample_fraction": 1.0}, {"subsample_fraction": 0.75}, {"subsample_fraction": 0.5},
        {"subsample_fraction": 0.5, "method": "steps_matched"}, {"subsample_fraction": 0.5, "method": "resampled"}]
    # A later wave that reopens only p = 0.75 runs no control; one that reopens 0.5 runs both.
    assert spec.threshold.cells([0.75]) == [{"subsample_fraction": 0.75}]
    assert len(spec.threshold.cells([0.5])) == 3
    for bad, message in [("[0.6]", r"arm_p_grid=\[0.6\] is not allowed: a non-empty list of the p < 1 in p_grid "
                                    r"\(\[0.75, 0.5\]\)"),
                         ("[1.0]", "arm_p_grid=.*is not allowed"), ("[]", "arm_p_grid=.*is not allowed")]:
        with pytest.raises(SpecError, match=message):
            load_study(write(tmp_path, variant(grid="[1.0, 0.75, 0.5]").replace(
                '"threshold": {', f'"threshold": {{"arms": ["subsample", "resampled"], "arm_p_grid": {bad}, ')))
    with pytest.raises(SpecError, match="arm_p_grid needs a control arm"):
        load_study(write(tmp_path, variant(grid="[1.0, 0.75, 0.5]").replace(
            '"threshold": {', '"threshold": {"arm_p_grid": [0.5], ')))


TUNE_ONLY = """
STUDY = {"name": "demo", "env_id": "CartPole-v1",
         "tune": {"space": {"d_model": {"choice": [64, 128]}}, "num_samples": 2, "budget_steps": 2800}}
"""
THRESHOLD_ONLY = """
STUDY = {"name": "demo", "env_id": "CartPole-v1", "threshold": {"p_grid": [1.0, 0.75], "seeds": [0, 1],
                                                               "budget_steps": 2800}}
"""


def test_an_option_for_a_stage_the_file_lacks_names_the_option(tmp_path: Path) -> None:
    tune_only, threshold_only = write(tmp_path, TUNE_ONLY), tmp_path / "threshold_only.py"
    threshold_only.write_text(textwrap.dedent(THRESHOLD_ONLY))
    with pytest.raises(SpecError, match=r"^--p-grid: the study has no threshold stage \(it sets threshold.p_grid\)$"):
        load_study(tune_only, {"p_grid": [1.0, 0.5]})
    with pytest.raises(SpecError, match=r"^--seeds: the study has no threshold stage"):
        load_study(tune_only, {"seeds": [0, 1, 2]})
    with pytest.raises(SpecError, match=r"^--num-samples: the study has no tune stage \(it sets tune.num_samples\)$"):
        load_study(threshold_only, {"num_samples": 3})
    # Options that apply go where they belong, and the file's stages stay the file's.
    assert load_study(tune_only, {"num_samples": 3, "budget_steps": 4200}).stages == ("tune",)
    assert load_study(threshold_only, {"seeds": [0, 1, 2]}).threshold.seeds.fixed == (0, 1, 2)


@pytest.mark.parametrize(("section", "option"), [("tune", '"seed": -1'), ("tune", '"search": {"seed": -2}')])
def test_negative_tune_seeds_are_refused(tmp_path: Path, section: str, option: str) -> None:
    body = TUNE_ONLY.replace('"budget_steps": 2800}', f'"budget_steps": 2800, {option}}}')
    with pytest.raises(SpecError, match=r"seed=-[12] is not allowed: an integer >= 0"):
        load_study(write(tmp_path, body))


@pytest.mark.parametrize(("base", "message"), [
    ('{"gamma": "0.99"}', r"base: gamma='0.99' \(str\) is not allowed: gamma must be a finite number"),
    ('{"anneal_lr": "false"}', r"base: anneal_lr='false' \(str\) is not allowed: anneal_lr must be true or false"),
])
def test_a_base_value_of_the_wrong_type_names_the_file_and_key(tmp_path: Path, base: str, message: str) -> None:
    body = THRESHOLD_ONLY.replace('"env_id": "CartPole-v1",', f'"env_id": "CartPole-v1", "base": {base},')
    with pytest.raises(SpecError, match=message):
        load_study(write(tmp_path, body))


def test_cli_reports_a_wrong_type_in_one_error_line(tmp_path: Path) -> None:
    body = THRESHOLD_ONLY.replace('"env_id": "CartPole-v1",', '"env_id": "CartPole-v1", "base": {"gamma": "0.99"},')
    result = run_study(str(write(tmp_path, body)), "--dry-run", cwd=tmp_path, timeout=120)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ") and "gamma='0.99' (str) is not allowed" in lines[0]


def test_the_readme_lists_the_real_hopper_file() -> None:
    # README.md shows "the whole Hopper study" as a listing: it must be the file, to the character.
    readme = (ROOT / "README.md").read_text()
    listings = re.findall(r"The whole Hopper study[^\n]*:\n\n```python\n(.*?)```\n", readme, flags=re.S)
    assert len(listings) == 1, "README.md should show the whole Hopper study once, in a ```python block"
    assert listings[0] == (ROOT / "search_spaces" / "hopper.py").read_text()
