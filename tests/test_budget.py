"""The threshold stage's budget (a cap on the whole stage in env steps or hours), the dry run's power
plan, and the record's cost of an answer. No Ray: the stage's stop is met on a resumed stage whose first
wave is finished; the plan and the cost read the committed results and archives."""

from __future__ import annotations

import dataclasses
import json
import textwrap
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from records import names as N
from study.spec import SeedPlan, SpecError, load_study, parse_budget_option
from study.stages.threshold import budget_stop, fit_budget, run_threshold, threshold_plan, wave_price
from study.state import FINISHED, StageState, Wave, fingerprint
from tests.study_helpers import ROOT, study_context

RESULTS = ROOT / "results"
HOPPER = ROOT / "search_spaces" / "hopper.py"


@pytest.fixture(scope="module")
def cartpole():
    """The committed CartPole-v1 archive's tables, read once (seconds)."""
    from records.archive import ArchiveRunSource

    return ArchiveRunSource(RESULTS / "cartpole" / "archive")


def write(tmp_path: Path, budget: str = "", name: str = "b") -> Path:
    path = tmp_path / f"{name}_space.py"
    path.write_text(textwrap.dedent(f"""
        STUDY = {{
            "name": "{name}", "env_id": "CartPole-v1", "preset": None, "seeds_per_trial": 2,
            "threshold": {{"p_grid": [1.0, 0.75], "seeds": {{"initial": 2, "step": 2, "max": 8}},
                           "budget_steps": 2800, "arms": ["subsample", "steps_matched"]{budget}}},
        }}
    """))
    return path


# -- the spec and its option ------------------------------------------------------------------------

def test_the_budget_option_takes_env_steps_or_hours_and_is_checked_like_the_file(tmp_path: Path) -> None:
    assert parse_budget_option("1.2e8") == {"env_steps": 1.2e8} == parse_budget_option("120M")
    assert parse_budget_option("500k") == {"env_steps": 5e5} and parse_budget_option("3h") == {"hours": 3.0}
    for bad in ("3x", "-5", "0h", "h", "nanM"):
        with pytest.raises(SpecError, match=rf"^--threshold-budget: '{bad}' is not allowed: env steps"):
            parse_budget_option(bad)
    path = write(tmp_path)
    assert load_study(path).threshold.budget is None
    spec = load_study(path, {"threshold_budget": "50k"})
    assert (spec.threshold.budget.env_steps, spec.threshold.budget.hours) == (5e4, None)
    # The first wave (1.0, 0.75 and the control at 0.75: 3 cells x 2 seeds x 2800) always runs: 16.8k.
    with pytest.raises(SpecError, match=r"^--threshold-budget: env_steps=16799 is not allowed: at least the "
                                        r"first wave's 16.8k \(16800 env steps: 3 cells x 2 seeds x 2.8k\)"):
        load_study(path, {"threshold_budget": "16799"})
    both = load_study(write(tmp_path, ', "budget": {"env_steps": 16800, "hours": 0.5}'))
    assert (both.threshold.budget.env_steps, both.threshold.budget.hours) == (16800.0, 0.5)
    with pytest.raises(SpecError, match=r"b_space.py: threshold.budget: hours=True is not allowed"):
        load_study(write(tmp_path, ', "budget": {"hours": True}'))


def test_the_budget_stays_out_of_the_plan_fingerprint(tmp_path: Path) -> None:
    """--resume may raise or lower the budget: it decides only whether another wave starts."""
    path = write(tmp_path)
    plans = [threshold_plan(load_study(path, {"threshold_budget": b}), None) for b in (None, "1M", "2h")]
    assert len({fingerprint(p) for p in plans}) == 1


# -- the stop ------------------------------------------------------------------------------------------

def wave(trials: list[tuple[float, list[int]]], wall: float | None = None) -> Wave:
    summary = {} if wall is None else {"wall_time_s": wall}
    return Wave("x", [{"p": p, "seeds": s} for p, s in trials], status=FINISHED, summary=summary)


def test_a_wave_is_priced_with_its_control_arms_and_the_stage_stops_before_it_passes_the_budget() -> None:
    spec = load_study(HOPPER)
    th, rollout = spec.threshold, spec.rollout_steps()
    per_seed = 1_200_128  # 1.2M in whole rollouts of 2048
    first = [(p, [0, 1, 2, 3, 4]) for p in th.p_grid]
    assert wave_price(th, th.p_grid, 5, rollout) == 12 * 5 * per_seed == 72_007_680  # the committed wave 1
    assert wave_price(th, [1.0, 0.9], 5, rollout) == 2 * 5 * per_seed  # no control at 0.9
    assert wave_price(th, [0.75], 5, rollout) == 3 * 5 * per_seed  # 0.75 with both controls
    waves = [wave(first), wave([(1.0, [5, 6, 7, 8, 9]), (0.75, [5, 6, 7, 8, 9])])]
    spent = (12 + 4) * 5 * per_seed  # 96.0M
    # The file's 180M: p = 1 and 0.75 again (4 cells, 24.0M) fits; four times p = 0.75's 3 cells does not.
    assert budget_stop(th, waves, [1.0, 0.75], 5, rollout, 2) is None
    limited = dataclasses.replace(th, budget=dataclasses.replace(th.budget, env_steps=spent + 24_002_559))
    assert budget_stop(limited, waves, [1.0, 0.75], 5, rollout, 2) == (
        "[threshold] wave 3 would take 24M env steps; 24M left of the 120M budget: no more waves")
    assert budget_stop(dataclasses.replace(limited, budget=dataclasses.replace(
        th.budget, env_steps=spent + 24_002_560)), waves, [1.0, 0.75], 5, rollout, 2) is None
    assert budget_stop(dataclasses.replace(th, budget=None), waves, [1.0, 0.75], 5, rollout, 2) is None


def test_a_wave_over_the_budget_keeps_the_head_of_the_schedule_when_that_fits() -> None:
    """The schedule's p come in priority order (p = 1 first): a wave that would pass the budget is cut
    from its end, never below p = 1 and one other p; when even that passes, the stage stops."""
    from study.spec import StageBudget

    th, rollout = load_study(HOPPER).threshold, load_study(HOPPER).rollout_steps()
    cell = wave_price(th, [1.0], 5, rollout)  # p = 1 and 0.9 one cell each; 0.75 three (its controls)

    def budget(cells: float):  # type: ignore[no-untyped-def]
        return dataclasses.replace(th, budget=StageBudget(env_steps=cells * cell))

    assert fit_budget(budget(2.5), [], [1.0, 0.9, 0.75], 5, rollout, 1) == ([1.0, 0.9], None)
    assert fit_budget(budget(10), [], [1.0, 0.9, 0.75], 5, rollout, 1) == ([1.0, 0.9, 0.75], None)
    ps, stop = fit_budget(budget(1.5), [], [1.0, 0.9, 0.75], 5, rollout, 1)
    assert ps == [1.0, 0.9, 0.75] and stop is not None and stop.endswith("no more waves")


def test_an_hours_budget_is_converted_at_the_rate_the_waves_ran() -> None:
    spec = load_study(HOPPER, {"threshold_budget": "3h"})
    th, rollout = spec.threshold, spec.rollout_steps()
    first = [(p, list(range(5))) for p in th.p_grid]
    # No measured wave yet: no rate, the wave runs (the first always does).
    assert budget_stop(th, [wave(first)], [1.0, 0.9], 5, rollout, 1) is None
    # 72.0M in 2 h: 10,001 env steps/s; 1 h left buys 36.0M, so p = 1 and 0.9 (12.0M) fit, 12 cells do not.
    measured = [wave(first, wall=7200.0)]
    assert budget_stop(th, measured, [1.0, 0.9], 5, rollout, 1) is None
    assert budget_stop(th, measured, th.p_grid, 5, rollout, 1) == (
        "[threshold] wave 2 would take 72M env steps (2 h at the stage's measured 10,001 env steps/s); "
        "1 h left of the 3 h budget: no more waves")


def test_the_stage_stops_at_its_budget_and_records_why_on_its_mlflow_run(tmp_path: Path, capsys) -> None:
    """A resumed stage whose first wave is finished: the wave that would pass the budget is not added, the
    console and the stage run's tag say why, and the stage ends (no Ray: no wave ran)."""
    from study.tracking import new_stage_run

    spec = load_study(write(tmp_path, ', "budget": {"env_steps": 25000}'))
    ctx = study_context(spec, tmp_path, resume=True)
    plan = threshold_plan(spec, None)
    run_id = new_stage_run(MlflowClient(ctx.tracking_uri), ctx.experiment_id, N.STAGE_THRESHOLD, {})
    first = Wave(str(tmp_path / "w1"), [{"p": 1.0, "seeds": [0, 1]}, {"p": 0.75, "seeds": [0, 1]}],
                 status=FINISHED, summary={"trials": 3, "seed_runs": 6, "env_steps": 16800.0, "wall_time_s": 1.0})
    ctx.state.stages[N.STAGE_THRESHOLD] = StageState("running", fingerprint(plan), plan, run_id, waves=[first])
    asked: list[int] = []

    def next_open(k: int) -> list[float]:
        asked.append(k)
        return [1.0, 0.75]  # 3 cells x 2 seeds x 2800 = 16.8k: 8.2k are left

    outcome = run_threshold(ctx, None, next_open)
    out = capsys.readouterr().out
    line = "wave 2 would take 16.8k env steps; 8.2k left of the 25k budget: no more waves"
    assert f"[threshold] {line}" in out and asked == [1] and outcome.failed == []
    stage = ctx.state.stages[N.STAGE_THRESHOLD]
    assert len(stage.waves) == 1 and stage.status == FINISHED
    run = MlflowClient(ctx.tracking_uri).get_run(run_id)
    assert run.data.tags[N.TAG_BUDGET] == line and run.info.status == "FINISHED"
    # A larger budget on --resume lets the same wave in (the plan is the same: no PlanChanged).
    bigger = load_study(spec.path, {"threshold_budget": "33600"})
    assert budget_stop(bigger.threshold, stage.waves, [1.0, 0.75], 2, spec.rollout_steps(), 1) is None


def test_the_report_says_the_budget_stopped_the_waves(cartpole, tmp_path: Path, monkeypatch) -> None:
    """The stage run's tag (as the stage sets it) reaches report.md and summary.json, and the committed
    studies show theirs as their stage set it: CartPole-v1's extension was stopped by its 90M budget, the
    four others (never extended) name none (tests/test_results.py rebuilds them). The figures are not
    drawn."""
    import warnings

    from analysis import report as R
    from analysis.report import write_files

    monkeypatch.setattr(R, "plot_curves", lambda env, runs, path, level: path)
    monkeypatch.setattr(R, "plot_grid", lambda env, path: path)
    monkeypatch.setattr(R, "plot_dose", lambda env, dose, path: path)
    from analysis.loader import source_settings
    from records.source import RunRecord

    line = "wave 5 would take 10M env steps; 4.9M left of the 50M budget: no more waves"

    class Tagged(type(cartpole)):
        def __init__(self) -> None:
            self.__dict__.update(cartpole.__dict__)

        def stage_runs(self) -> list[RunRecord]:
            return [dataclasses.replace(r, tags={**r.tags, N.TAG_BUDGET: line}) for r in super().stage_runs()]

    settings = source_settings(cartpole)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, report, summary, _ = write_files(Tagged(), tmp_path, settings.margins, settings.alpha, settings.looks,
                                            kl_estimate=settings.kl_estimate, max_seeds=settings.max_seeds)
    assert f"- budget: {line} (the threshold stage's budget stopped the waves)" in report.read_text()
    assert json.loads(summary.read_text())["budget_stop"] == line
    stopped = "wave 8 would take 5.01M env steps; 2.29M left of the 90M budget: no more waves"
    assert f"- budget: {stopped} (the threshold stage's budget stopped the waves)" in \
        (RESULTS / "cartpole" / "report.md").read_text()
    assert json.loads((RESULTS / "cartpole" / "summary.json").read_text())["budget_stop"] == stopped
    for env in ("acrobot", "lunarlander", "halfcheetah", "hopper"):  # extended or not: report and summary agree
        stop = json.loads((RESULTS / env / "summary.json").read_text()).get("budget_stop")
        report_text = (RESULTS / env / "report.md").read_text()
        if stop is None:
            assert "- budget:" not in report_text, env
        else:
            assert f"- budget: {stop} (the threshold stage's budget stopped the waves)" in report_text, env


# -- the power plan --------------------------------------------------------------------------------------

def criterion(verdict: str, design: int | None, plug_in: int | None = None) -> dict:
    return {"verdict": verdict, "seeds_needed_design": design, "seeds_needed": plug_in}


def test_the_power_plan_prices_the_seeds_each_open_p_needs(tmp_path: Path) -> None:
    from study.power_plan import PlanSource, plan_lines

    spec = load_study(write(tmp_path, ', "budget": {"env_steps": 60000}'))
    env = {"seeds": {"1": 4, "0.75": 2}, "verdicts": {"0.75": {
        "kl": {"criteria": {"level_tail": criterion("inconclusive", 5, 9), "level_learning": criterion("equivalent", 2)}},
        "critic_loss": {"criteria": {"variability_tail": criterion("inconclusive", None)}}}}}
    lines = plan_lines(spec, PlanSource("a test", env, rate=1000.0, rate_where="1,000 env steps/s, given"))
    text = "\n".join(lines)
    # 5 seeds per side, on the waves (2, 4, 6, ...): 6. p = 0.75 and its control get 4 more each, p = 1 2
    # more: 10 seed runs x 2800 = 28k env steps, 28 s at 1000/s; spent 4 + 2 x 2 = 8 seed runs (22.4k).
    assert "p = 0.75 (2 seeds; 4 at p = 1): kl level_tail 5 (9)" in text
    assert "not settleable with 100 seeds per side: critic_loss variability_tail" in text
    assert "-> 6 seeds per side: 10 seed runs (2 cell(s) at p = 0.75, and p = 1), 28k env steps, 0.0078 h here" in text
    assert "every settleable p: 10 seed runs, 28k env steps, 0.0078 h here (p = 1 to 6 seeds); spent so far 22.4k" in text
    assert "the paper's p = 0.75 alone: 10 seed runs, 28k env steps, 0.0078 h here (within the budget)" in text
    assert "the budget 60k env steps covers it (50.4k with what is spent)" in text
    tight = load_study(spec.path, {"threshold_budget": "50k"})
    text = "\n".join(plan_lines(tight, PlanSource("a test", env, rate=1000.0)))
    assert "the budget 50k env steps does not cover it: 50.4k env steps would (0.014 h here)" in text
    assert "(past the budget)" in text


def test_the_dry_run_plan_reads_the_committed_results_and_an_archive_the_same(cartpole) -> None:
    """The plan from results/cartpole/archive (re-analysed with the study's settings) is the plan from
    the summary.json that archive rebuilds, when the settings are the committed study's (the file as it is:
    the committed study was extended to its plan of up to 40 seeds); read with the first plan (up to 20),
    the seeds past it are the last look's."""
    from study.power_plan import plan_lines, plan_source, reanalysed

    spec = load_study(ROOT / "search_spaces" / "cartpole.py")
    from_summary = plan_source(spec, RESULTS / "cartpole", None)
    from_archive = reanalysed(cartpole, spec, "the archive")
    assert from_archive.env["verdicts"] == from_summary.env["verdicts"]
    lines = plan_lines(spec, from_summary)
    assert lines[1:] == plan_lines(spec, from_archive, from_summary.rate, from_summary.rate_where)[2:]
    assert "rate: 44,036 env steps/s, measured over the threshold stage of" in lines[1]
    assert any(line.startswith("  p = 0.75 (15 seeds; 35 at p = 1): eval_return final_return 36 (36)") for line in lines)
    assert any(line.startswith("  the paper's p = 0.75 alone: 80 seed runs, 40.1M env steps") for line in lines)
    first = dataclasses.replace(spec, threshold=dataclasses.replace(
        spec.threshold, seeds=SeedPlan(initial=5, step=5, max=20)))  # the plan the study first ran
    assert reanalysed(cartpole, first, "the archive").env["seeds"] == from_summary.env["seeds"]
    with pytest.raises(SpecError, match=r"^--plan-from: .* is not allowed: a folder or file with a summary.json"):
        plan_source(spec, ROOT / "search_spaces", None)


# -- the cost of an answer -------------------------------------------------------------------------------

def test_the_record_says_what_each_wave_bought(cartpole) -> None:
    """Re-analysed up to each wave: cumulative env steps and seeds as the waves added them, and the last
    wave's answer is the committed summary's."""
    from records.archive import read_archive
    from study.results import answer_cost, cost_lines

    folder = RESULTS / "cartpole"
    record = json.loads((folder / "record.json").read_text())
    summary = json.loads((folder / "summary.json").read_text())["envs"]["CartPole-v1"]
    manifest, _ = read_archive(folder / "archive")
    stage = next(s for s in manifest["study"]["stages"] if s["stage"] == N.STAGE_THRESHOLD)
    waves = next(s for s in record["stages"] if s["stage"] == N.STAGE_THRESHOLD)["waves"]
    cost = answer_cost(cartpole, stage["waves"], [w["env_steps"] for w in waves])
    # Waves 1-4 as first run (p = 1 and 0.9 up to 20 seeds), 5-7 the extension's (p = 0.75 among them).
    assert [c["env_steps"] for c in cost] == [30_072_000.0, 35_084_000.0, 40_096_000.0, 45_108_000.0,
                                              62_650_000.0, 80_192_000.0, 87_710_000.0]
    assert [c["seeds"]["1"] for c in cost] == [5, 10, 15, 20, 25, 30, 35]
    assert [c["seeds"]["0.75"] for c in cost] == [5, 5, 5, 5, 10, 15, 15]
    last = cost[-1]
    assert last["seeds"] == summary["seeds"]
    assert last["model_free"] == {"interval": [summary["p_different"], summary["p_star"]],
                                  "width": summary["p_star"] - (summary["p_different"] or 0.0)}
    assert last["model_based"]["interval"][1] == summary["dose"]["p_model"]
    at = [c["verdict"] for v in summary["verdicts"]["0.75"].values() for c in v["criteria"].values()]
    assert last["decided_at_0.75"]["pairwise"] == [sum(v in ("equivalent", "different") for v in at), len(at)]
    assert cost[0]["decided_at_0.75"]["pairwise"][0] < last["decided_at_0.75"]["pairwise"][0]
    table = cost_lines(cost)
    assert table[0] == "## What the env steps bought" and len([ln for ln in table if ln.startswith("| ")]) == 1 + 7  # the header and a row per wave


def test_plan_from_needs_the_dry_run(tmp_path: Path, capsys) -> None:
    from study.run import main

    assert main([str(write(tmp_path)), "--plan-from", str(RESULTS / "cartpole")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --plan-from ") and "allowed only with --dry-run" in err and "Traceback" not in err
    assert main([str(write(tmp_path)), "--threshold-budget", "lots", "--dry-run"]) == 2
    assert capsys.readouterr().err.startswith("error: --threshold-budget: 'lots' is not allowed: env steps")
