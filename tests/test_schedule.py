"""The seed schedule (analysis/schedule.py): its choices on constructed analyses, its record in MLflow and
the report, the threshold stage's ``settle`` key, and a small seeded simulation that today's schedule
(analysis.walk.open_p: the walk's stop p alone) fails."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from analysis.criteria import SCALE_DIFFERENCE, CriterionSpec
from analysis.model import Harm, Verdict
from analysis.schedule import (WAVE_TAG, CriterionState, Plan, Wave, next_wave, planned_level, wave_tag,
                               wave_lines)

GRID = (1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5)
E, I, D = Verdict.EQUIVALENT, Verdict.INCONCLUSIVE, Verdict.DIFFERENT


def verdicts(**by_p: Verdict) -> dict[float, Verdict]:
    """{p: verdict} with every p below 1 equivalent unless named (p0_85=I -> 0.85: inconclusive)."""
    out = {p: E for p in GRID if p < 1.0}
    out.update({float(k[1:].replace("_", ".")): v for k, v in by_p.items()})
    return out


def dose(tolerated: float, at: dict[float, Verdict], crossing: float | None = None,
         interval: tuple[float | None, float | None] = (None, None)) -> SimpleNamespace:
    """A dose-response result as analysis.dose.DoseResult has it (the fields the schedule reads)."""
    doses = tuple(round(1.0 - p, 12) for p in GRID[1:][::-1])
    return SimpleNamespace(decidable=True, doses=doses, tolerated_drop=tolerated, crossing=crossing,
                           crossing_interval=interval,
                           verdicts=tuple(at.get(round(1.0 - d, 12), E) for d in doses))


def plan(seeds: int = 5, **kw) -> Plan:  # type: ignore[no-untyped-def]
    return Plan(GRID, {p: seeds for p in GRID}, 20, **kw)


def test_the_walk_edge_gets_seeds_with_the_baseline_first_and_a_reason() -> None:
    crit = [CriterionState("entropy", "level_tail", True, verdicts(p0_85=I)),
            CriterionState("kl", "level_tail", True, verdicts())]
    wave = next_wave(crit, plan(settle=()))
    assert wave.ps == (1.0, 0.85)
    assert wave.reasons[0.85] == "walk edge (inconclusive at 0.85: entropy level_tail)"
    assert wave.lines()[0].startswith("p = 1: baseline")
    # An unsettleable criterion open at the same p neither moves the edge nor is named as its reason.
    crit.append(CriterionState("critic_loss", "level_tail", False, verdicts(p0_9=I, p0_85=I)))
    assert next_wave(crit, plan(settle=())).reasons[0.85] == "walk edge (inconclusive at 0.85: entropy level_tail)"


def test_an_unsettleable_criterion_never_pulls_seeds() -> None:
    """Open at 0.9 and at 0.75 (the settle list) and unfitted: settleable it pulls both; not, nothing."""
    open_everywhere = verdicts(p0_9=I, p0_75=I)
    assert next_wave([CriterionState("critic_loss", "level_tail", True, open_everywhere)], plan()).ps == (1.0, 0.9, 0.75)
    wave = next_wave([CriterionState("critic_loss", "level_tail", False, open_everywhere,
                                     dose(0.0, {0.9: I}, 0.05, (0.0, 0.2))),
                      CriterionState("entropy", "level_tail", True, verdicts(),
                                     dose(0.5, {}))], plan())
    assert wave.ps == () and "settled" in wave.why_none
    assert "no criterion is settleable" in next_wave(
        [CriterionState("critic_loss", "level_tail", False, open_everywhere)], plan()).why_none


def test_the_model_bound_goes_to_the_next_p_beside_it_and_both_sides_of_the_crossing() -> None:
    """Tolerated down to 0.85 (d = 0.15); 0.8 not shown inside; crossing at d = 0.28 [0.20, 0.39]."""
    fit = dose(0.15, {0.8: I, 0.75: I, 0.7: I, 0.65: D, 0.5: D}, 0.28, (0.2, 0.39))
    crit = [CriterionState("eval_return", "final_return", True, verdicts(), fit)]
    seeds = {p: 5 for p in GRID} | {1.0: 10, 0.85: 10}
    wave = next_wave(crit, Plan(GRID, seeds, 20, settle=()))
    assert set(wave.ps) == {1.0, 0.8, 0.75, 0.7}, wave.lines()
    assert wave.reasons[0.8].startswith("model bound: next p to claim 0.8 (eval_return final_return")
    assert ("model bound: estimated crossing 0.72 [0.61, 0.80] (eval_return final_return), nearest tested p "
            "0.7 / 0.75") in wave.reasons[0.7]
    # beside 0.8 the p with the fewer seeds (0.75: 5, not 0.85: 10) sets the bound's df
    assert "beside 0.8" in wave.reasons[0.75] or "crossing" in wave.reasons[0.75]
    # shown different at the next p: the model-based threshold is pinned, nothing pulled
    pinned = dose(0.15, {0.8: D}, 0.18, (0.16, 0.2))
    assert next_wave([CriterionState("eval_return", "final_return", True, verdicts(), pinned)],
                     plan(settle=())).ps == ()


def test_the_settle_list_names_its_undecided_settleable_criteria() -> None:
    crit = [CriterionState("entropy", "level_tail", True, verdicts(p0_9=I, p0_75=I)),
            CriterionState("critic_loss", "level_tail", True, verdicts(p0_75=Verdict.INSUFFICIENT)),
            CriterionState("value_bias", "level_tail", False, verdicts(p0_75=I))]
    wave = next_wave(crit, plan())
    assert wave.ps == (1.0, 0.9, 0.75)
    assert wave.reasons[0.75] == "settle 0.75: entropy level_tail, critic_loss level_tail undecided (settleable)"
    assert next_wave(crit, plan(settle=())).ps == (1.0, 0.9)  # without the list only the walk edge


def test_settled_or_out_of_seeds_gives_nothing_and_says_why() -> None:
    done = [CriterionState("entropy", "level_tail", True, verdicts(p0_5=D), dose(0.35, {0.5: D}, 0.4, (0.36, 0.45)))]
    assert next_wave(done, plan()).ps == ()
    open_ = [CriterionState("entropy", "level_tail", True, verdicts(p0_9=I))]
    wave = next_wave(open_, plan(seeds=20))
    assert wave.ps == () and wave.why_none.startswith("no seeds left: 0.9")


def test_a_cap_keeps_the_p_that_serve_most_goals() -> None:
    """0.75 is the walk edge, the model's next p and the settle list; 0.9 ... no: the cap keeps 0.75."""
    fit = dose(0.2, {0.75: I, 0.7: I}, 0.3, (0.22, None))
    crit = [CriterionState("entropy", "level_tail", True, verdicts(p0_75=I, p0_7=I), fit),
            CriterionState("kl", "level_tail", True, verdicts(p0_5=I))]
    wave = next_wave(crit, plan(max_ps=1))
    assert wave.ps == (1.0, 0.75)
    assert {"walk edge", "model bound", "settle 0.75"} <= {part.split(" (")[0].split(":")[0]
                                                          for part in wave.reasons[0.75].split("; ")}


def test_the_settleability_level_is_the_plans_last_look() -> None:
    """Four O'Brien-Fleming looks at alpha 0.05: the last look's 0.0427 (docs/analysis.md)."""
    assert planned_level(4, 0.05) == pytest.approx(0.0427, abs=2e-4)
    assert planned_level(1, 0.05) == pytest.approx(0.05)


def test_each_waves_choice_is_tagged_on_the_stage_run_and_the_report_says_it(tmp_path: Path) -> None:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = client.create_experiment("waves", artifact_location=(tmp_path / "art").as_uri())
    run_id = client.create_run(experiment).info.run_id
    client.set_tag(run_id, *wave_tag(1, {"Hopper-v5": Wave((1.0, 0.75), {1.0: "baseline (enters every comparison)",
                                                                     0.75: "settle 0.75: entropy level_tail undecided (settleable)"})}))
    client.set_tag(run_id, *wave_tag(2, {"Hopper-v5": Wave((), {}, "the answer is settled and the settle list decided")}))
    tags = client.get_run(run_id).data.tags
    assert json.loads(tags[f"{WAVE_TAG}2"])["Hopper-v5"]["ps"] == [1.0, 0.75]
    assert wave_lines(tags) == [
        "- wave 2, p = 1: baseline (enters every comparison)",
        "- wave 2, p = 0.75: settle 0.75: entropy level_tail undecided (settleable)",
        "- wave 3: none added: the answer is settled and the settle list decided"]
    assert wave_lines({"other": "x"}) == []


# -- the threshold stage's settle key ---------------------------------------------------------------------

def _study(tmp_path: Path, threshold: str) -> Path:
    path = tmp_path / "study.py"
    path.write_text(f'STUDY = {{"name": "s", "env_id": "CartPole-v1", "preset": "paper", "threshold": {threshold}}}\n')
    return path


def test_settle_defaults_to_the_papers_p_and_is_checked(tmp_path: Path) -> None:
    from study.spec import SpecError, load_study

    assert load_study(_study(tmp_path, "{}")).threshold.settle == (0.75,)
    assert load_study(_study(tmp_path, '{"p_grid": [1.0, 0.9, 0.5]}')).threshold.settle == ()
    assert load_study(_study(tmp_path, '{"settle": [0.5, 0.75]}')).threshold.settle == (0.75, 0.5)
    assert load_study(_study(tmp_path, '{"settle": []}')).threshold.settle == ()
    for bad, named in (("[0.6]", "0.6"), ("[1.0]", "1.0"), ('["0.75"]', "'0.75'"), ("0.75", "0.75")):
        with pytest.raises(SpecError) as err:
            load_study(_study(tmp_path, f'{{"settle": {bad}}}'))
        assert "settle" in str(err.value) and named in str(err.value), err.value
    with pytest.raises(SpecError, match=r"p < 1 of p_grid \(\[0\.9, 0\.85"):
        load_study(_study(tmp_path, '{"settle": [0.6]}'))


def test_a_bad_settle_is_one_error_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from study.run import main

    assert main([str(_study(tmp_path, '{"settle": [0.6]}')), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "settle: 0.6 is not allowed" in err[0], err


# -- a small simulation today's schedule fails --------------------------------------------------------------

def test_the_schedule_settles_075_and_narrows_the_walk_where_todays_feeds_an_unsettleable_stop() -> None:
    """Two criteria, no effect: entropy settleable (seed SD 0.7 margins), critic_loss not (SD 3 margins,
    as CartPole-v1's tail critic_loss). Today's schedule feeds the all-criteria stop, 0.9, blocked by
    critic_loss for good; the schedule walks the settleable criterion and settles 0.75, at the same 70
    seed runs and on the same seeds. Today's fails both checks on these samples."""
    from benchmarks.schedule_simulation import SHAPES, World, simulate

    specs = tuple(CriterionSpec(m, "level_tail", "tail", SCALE_DIFFERENCE, Harm.BOTH, 1.0, 0.01)
                  for m in ("entropy", "critic_loss"))
    base = np.random.default_rng(1).standard_normal((20, 2)) * np.array([0.7, 3.0])
    world = World(specs, base, SHAPES["flat"])
    rows = {s: [simulate(world, s, 100 + i, budget=70, resamples=50) for i in range(6)] for s in ("old", "new")}
    decided = {s: np.mean([r["decided_075"] for r in rows[s]]) for s in rows}
    p_star = {s: np.mean([r["p_star"] for r in rows[s]]) for s in rows}
    spent = {s: np.mean([r["spent"] for r in rows[s]]) for s in rows}
    assert spent["new"] <= spent["old"] == 70.0
    assert decided["new"] >= 0.8 and decided["new"] >= decided["old"] + 0.15, decided
    assert p_star["new"] <= p_star["old"] - 0.03, p_star


# -- the stage's wiring ---------------------------------------------------------------------------------------

@pytest.mark.filterwarnings("ignore::analysis.model.ThresholdWarning")
def test_the_stage_asks_the_schedule_prints_why_and_tags_the_choice(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """open_p_after_waves on a real MLflow store (CartPole-v1 runs at p = 1 ... 0.5, 10 seeds; at 5 the
    synthetic seeds' spread is below the SD floor and the model's floored bound at df 4 leaves kl open at
    0.9, so the answer would not be settled): one console
    line per p it opens, the choice tagged on the stage run, and the report's Waves part from that tag."""
    from mlflow.tracking import MlflowClient
    from test_report import log_threshold_study

    from analysis.report import write_files
    from records.source import MlflowRunSource
    from study.spec import SeedPlan, ThresholdStageSpec
    from study.stages.threshold import open_p_after_waves

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    exp_id, stage_id = log_threshold_study(client, tmp_path, "study", (1.0, 0.9, 0.8, 0.75, 0.7, 0.5), n_seeds=10)
    th = ThresholdStageSpec((1.0, 0.9, 0.8, 0.75, 0.7, 0.5), SeedPlan(initial=5, step=5, max=20), 10_000)
    spec = SimpleNamespace(threshold=th, env_kwargs=None, env_module=None, return_range=None)
    ctx = SimpleNamespace(spec=spec, tracking_uri=uri, experiment_id=exp_id)
    opened = open_p_after_waves(ctx, stage_id, 1)  # type: ignore[arg-type]
    out = capsys.readouterr().out
    # This store's answer is settled (p* = 0.7, p = 0.5 different; the model's next p shown different
    # too; 0.75 equivalent): no p, and one line saying why.
    lines = [line for line in out.splitlines() if line.startswith("[threshold] wave 2 (CartPole-v1): ")]
    assert opened == [] and lines == [("[threshold] wave 2 (CartPole-v1): the answer is settled and the settle "
                                       "list decided: no p left open")], out
    body = json.loads(client.get_run(stage_id).data.tags[f"{WAVE_TAG}2"])["CartPole-v1"]
    assert body["ps"] == [] and body["why_none"].startswith("the answer is settled")
    _, report, _, _ = write_files(MlflowRunSource(client, client.get_experiment(exp_id)), tmp_path / "report")
    text = report.read_text()
    assert "## Waves" in text and "- wave 2: none added: the answer is settled" in text
