"""Capped returns for any environment and the report's lines about them (issue 33, items 4 and 6's report
parts): a declared ``"return_range"`` (study/spec.py), a cap inferred from a time limit and a bounded
per-step reward (trainables/envs.py ``return_cap``, analysis/margins.py ``env_facts``), a cap the seeds
show where none is known (analysis/criteria.py ``observed_ceiling``); the paper's column only for the
paper's environments, every n/a explained, the console's final return the report's statistic, and a
baseline that does not beat random headlined as such.

Real gymnasium environments, a real sqlite MLflow store in ``tmp_path``; the seeds are constructed
histories (no Ray). The error-rate simulation is a seeded small version of benchmarks/return_caps.py.
"""

from __future__ import annotations

import functools
import json
import math
import warnings
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from analysis import analyse
from analysis.criteria import SCALE_DIFFERENCE, Ceiling, CriterionSpec, judge, observed_ceiling
from analysis.criteria import Sample
from analysis.margins import ENV_FACTS, PARAM_RETURN_RANGE, EnvFacts, env_facts
from analysis.model import Harm, History, RunKey, SeedRun, SeedsNeeded, Verdict
from analysis.report import NA_LEGEND, criteria_paths, headline, paper_cell, seeds_text, write_report
from analysis.statistics import ceiling_seeds
from records import names
from study.spec import SpecError, load_study
from trainables.envs import STEP_REWARD_BOUNDS, return_cap
from trainables.ppo.metrics import ENV_STEPS, EVAL_RETURN
from tests.study_helpers import new_store

IP = "InvertedPendulum-v5"
ALPHA = 0.05
STEPS = np.arange(1, 21) * 1000.0  # 20 evaluations; the final window (env_steps 16000-20000) holds the last 5


# -- item 4: the cap -------------------------------------------------------------------------------------

def test_the_cap_is_inferred_from_the_time_limit_and_the_per_step_reward() -> None:
    assert (return_cap(IP).low, return_cap(IP).high) == (0.0, 1000.0)
    assert "time limit 1000 steps" in return_cap(IP).why
    # The time limit comes from env_kwargs where the study sets it.
    longer = return_cap("CartPole-v1", {"max_episode_steps": 1000})
    assert (longer.low, longer.high) == (0.0, 1000.0)
    assert (return_cap("Acrobot-v1").low, return_cap("Acrobot-v1").high) == (-500.0, 0.0)
    pendulum = return_cap("Pendulum-v1", {"g": 9.81})
    assert pendulum.low == pytest.approx(-200 * 16.2736044) and pendulum.high == 0.0
    # No cap where the reward is not bounded, may be changed, or is the user's own.
    for env_id, kwargs, why in (("HalfCheetah-v5", {}, "no per-step reward bound is known"),
                                ("LunarLander-v3", {}, "no per-step reward bound is known"),
                                ("CartPole-v1", {"sutton_barto_reward": True}, "sutton_barto_reward may change")):
        cap = return_cap(env_id, kwargs)
        assert not cap.known and why in cap.why, (env_id, cap)


@pytest.mark.parametrize("env_id", sorted(STEP_REWARD_BOUNDS))
def test_the_step_reward_bounds_hold_on_real_episodes(env_id: str) -> None:
    """Every reward of random episodes lies inside the table's bounds, and an episode's return inside the
    cap (a bound with the wrong sign or scale fails here)."""
    low, high, _ = STEP_REWARD_BOUNDS[env_id]
    cap = return_cap(env_id)
    env = gym.make(env_id)
    env.action_space.seed(0)
    for episode in range(3):
        env.reset(seed=episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            assert low - 1e-9 <= reward <= high + 1e-9, (env_id, reward)
            total += float(reward)
            done = terminated or truncated
        assert cap.low - 1e-6 <= total <= cap.high + 1e-6
    env.close()


@functools.lru_cache(maxsize=None)
def ip_facts() -> EnvFacts:
    """InvertedPendulum-v5's facts as a study without a preset gets them (measured once per session)."""
    return env_facts(IP)


def test_env_facts_take_the_declared_range_else_the_inferred_one() -> None:
    facts = ip_facts()
    assert facts.return_range == (0.0, 1000.0) and facts.range_source.startswith("inferred: time limit 1000")
    assert facts.source == "measured" and facts.action_dims == 1 and 0 < facts.random_return < 20
    declared = env_facts(IP, return_range=(0, 950))
    assert declared.return_range == (0.0, 950.0) and declared.range_source == "declared"
    # A table environment made with env_kwargs is measured as made: CartPole with a 1000-step limit.
    longer = env_facts("CartPole-v1", {"max_episode_steps": 1000})
    assert longer.return_range == (0.0, 1000.0) and longer.source == "measured"
    assert env_facts("CartPole-v1") is ENV_FACTS["CartPole-v1"]
    none = env_facts("HalfCheetah-v5", {"max_episode_steps": 100})
    assert none.return_range is None and "no per-step reward bound" in none.range_source


def test_return_range_is_a_checked_study_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from study.run import main

    def study(value: str) -> Path:
        path = tmp_path / "ip.py"
        path.write_text(f'STUDY = {{"name": "ip", "env_id": "{IP}", "preset": None, "return_range": {value},\n'
                        '         "threshold": {"p_grid": [1.0, 0.5], "seeds": [0, 1, 2], "budget_steps": 14000}}\n')
        return path

    assert load_study(study("[0, 1000]")).return_range == (0.0, 1000.0)
    assert load_study(study("None")).return_range is None
    for bad in ("[1000, 0]", "[0]", "[0, float('inf')]", "[True, 2]", "'0-1000'", "[0, 'a']"):
        with pytest.raises(SpecError, match=r"return_range=.* is not allowed: \[low, high\]: two finite numbers"):
            load_study(study(bad))
    assert main([str(study("[5, 5]")), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "return_range=[5, 5]" in err[0], err


# -- item 4: the guard on the case ---------------------------------------------------------------

def seed_run(finals: list[float] | np.ndarray) -> SeedRun:
    """A run whose last evaluations are ``finals`` (5: the final window's), half the first of them before."""
    finals = np.asarray(finals, dtype=float)
    values = np.concatenate([np.full(STEPS.size - finals.size, finals[0] / 2), finals])
    return SeedRun({EVAL_RETURN: History(STEPS, values)})


def runs_of(values: dict[float, list[float]], env_id: str = IP) -> dict[RunKey, SeedRun]:
    """Seeds with a constant final window at each value: {p: per-seed final returns}."""
    return {RunKey(env_id, p, s): seed_run([v] * 5) for p, vs in values.items() for s, v in enumerate(vs)}


def return_verdict(runs: dict[RunKey, SeedRun], facts: EnvFacts, p: float = 0.5, env_id: str = IP):  # type: ignore[no-untyped-def]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = analyse(runs, {env_id: facts}).envs[env_id]
    return env.verdicts[(p, EVAL_RETURN)].criteria[0], [str(w.message) for w in caught], env


def test_inverted_pendulum_at_its_cap_is_no_longer_equivalent() -> None:
    """The issue's case: 5 seeds per p, every one at 1000. Without a range (the rule before) the return is
    'equivalent' (estimate 0, interval about +-11.7); with InvertedPendulum-v5's inferred cap it is
    inconclusive, and the seeds needed say what the guard asks for."""
    runs = runs_of({1.0: [1000.0] * 5, 0.5: [1000.0] * 5})
    facts = ip_facts()
    before = judge(CriterionSpec(EVAL_RETURN, "final_return", "final", SCALE_DIFFERENCE, Harm.DECREASE,
                                 0.1 * (1000 - facts.random_return), 0.01 * (1000 - facts.random_return)),
                   np.full(5, 1000.0), np.full(5, 1000.0), ALPHA)
    assert before.verdict is Verdict.EQUIVALENT and before.estimate == 0.0
    assert before.ci_low == pytest.approx(-11.7, abs=0.3)
    after, _, _ = return_verdict(runs, facts)
    assert after.verdict is Verdict.INCONCLUSIVE and after.ci_low < -after.margin
    assert "ceiling guard: 0 of 5 seeds at p below the bound 1000" in after.note
    at_cap = ceiling_seeds(after.margin, 1000.0, ALPHA)
    assert after.seeds_design.n == at_cap and 25 <= at_cap <= 35
    # With that many seeds at the cap, equivalence is shown.
    shown, _, _ = return_verdict(runs_of({1.0: [1000.0] * at_cap, 0.5: [1000.0] * at_cap}), facts)
    assert shown.verdict is Verdict.EQUIVALENT


def test_without_a_known_range_seeds_tied_at_the_best_value_warn_and_guard() -> None:
    """The user's own environment (no range known): every seed of a p at the same best value is warned
    about and guarded as a cap; seeds that spread are not (the guard stays off, equivalence as before)."""
    facts = EnvFacts(5.0, 1)  # what env_facts gives a registered environment: measured, no range
    tied, notes, _ = return_verdict(runs_of({1.0: [1000.0] * 5, 0.5: [1000.0] * 5}, "Own-v0"), facts,
                                    env_id="Own-v0")
    assert tied.verdict is Verdict.INCONCLUSIVE and "ceiling guard" in tied.note
    warned = [n for n in notes if "ends at the same best value 1000" in n]
    assert len(warned) == 1 and "p = 1, 0.5" in warned[0] and '"return_range"' in warned[0]
    rng = np.random.default_rng(0)
    spread = {p: list(800.0 + rng.normal(0.0, 2.0, 5)) for p in (1.0, 0.5)}
    free, notes, _ = return_verdict(runs_of(spread, "Own-v0"), facts, env_id="Own-v0")
    assert free.verdict is Verdict.EQUIVALENT and "ceiling" not in free.note
    assert not [n for n in notes if "same best value" in n]


def test_observed_ceiling_needs_every_seed_of_a_p_at_the_best_value() -> None:
    finals = {1.0: Sample.of([1000.0, 1000.0, 1000.0]), 0.5: Sample.of([1000.0, 640.0, 1000.0])}
    ceiling, tied = observed_ceiling(finals, tolerance=0.5, floor=5.0)
    assert tied == (1.0,) and ceiling == Ceiling(1000.0, 995.0, 0.5)
    # Nearly equal is not a tie: continuous returns close together are not a cap.
    near = {1.0: Sample.of([1000.0, 999.99, 1000.0]), 0.5: Sample.of([999.0, 1000.0, 1000.0])}
    assert observed_ceiling(near, 0.5, 5.0) == (None, ())
    assert observed_ceiling({1.0: Sample.of([1000.0])}, 0.5, 5.0) == (None, ())  # one seed is no tie


def test_a_final_return_above_a_declared_range_is_noted() -> None:
    _, notes, _ = return_verdict(runs_of({1.0: [1000.0] * 3, 0.5: [1000.0] * 3}),
                                 EnvFacts(5.0, 1, return_range=(0.0, 500.0), range_source="declared"))
    assert any("above the return range's top 500 (declared)" in n for n in notes)


# -- item 4: error rates of the guard on a capped environment (small version of benchmarks/return_caps.py)

def capped_rates(n: int, drop: float, rule: str, studies: int, seed: int) -> dict[str, float]:
    """Verdict rates of InvertedPendulum-like studies: baseline seeds at the 1000 cap, seeds at p at the cap
    with probability 1 - q, else collapsed to the random return (5), q set for a mean drop of ``drop``
    margins. ``rule``: ``inferred`` (the range from env_facts), ``observed`` (no range: the seeds' tie),
    ``none`` (the rule before: no guard), ``never`` (a rule that never decides)."""
    from benchmarks.return_caps import capped_studies

    return capped_studies(n, drop, rule, studies, seed, ALPHA)


@pytest.mark.parametrize("n", [5, 10, 20])
def test_the_guard_keeps_false_equivalence_below_alpha_where_no_guard_did_not(n: int) -> None:
    studies = 300
    bound = ALPHA + 3 * math.sqrt(ALPHA * (1 - ALPHA) / studies)  # 0.088
    for rule in ("inferred", "observed"):
        assert capped_rates(n, 1.0, rule, studies, seed=n)["equivalent"] <= bound, rule
    assert capped_rates(n, 1.0, "none", studies, seed=n)["equivalent"] > bound  # the rule before fails it


def test_the_guard_still_accepts_an_equal_p_at_the_cap_with_enough_seeds() -> None:
    from benchmarks.return_caps import MARGIN, width

    for rule in ("inferred", "observed"):
        at_cap = ceiling_seeds(MARGIN, width(rule), ALPHA)
        assert capped_rates(at_cap, 0.0, rule, 1, seed=0)["equivalent"] == 1.0
        assert capped_rates(at_cap - 1, 0.0, rule, 1, seed=0)["equivalent"] == 0.0
    assert capped_rates(at_cap, 0.0, "never", 1, seed=0)["equivalent"] == 0.0  # the control can fail
    # A large drop is still seen as different with 20 seeds (the guard does not touch "different").
    assert capped_rates(20, 4.0, "inferred", 200, seed=3)["different"] >= 0.8
    assert capped_rates(20, 4.0, "never", 200, seed=3)["different"] == 0.0


# -- item 6: the report's lines and the console's final return --------------------------------------------

def log_study(client: MlflowClient, root: Path, experiment: str, env_id: str,
              finals: dict[float, list[list[float]]], stage_params: dict[str, str] | None = None) -> tuple[str, str]:
    """An experiment with a threshold stage run and one trial run per (p, seed) whose eval_return is
    constant at half its first final value before the final window and ``finals[p][seed]`` in it."""
    exp_id = client.create_experiment(experiment, artifact_location=(root / "artifacts" / experiment).as_uri())
    stage = client.create_run(exp_id, run_name=names.STAGE_THRESHOLD,
                              tags={names.TAG_ROLE: names.ROLE_STAGE, names.TAG_STAGE: names.STAGE_THRESHOLD})
    client.log_batch(stage.info.run_id, params=[Param(k, v) for k, v in (stage_params or {}).items()])
    for p, seeds in finals.items():
        for seed, window in enumerate(seeds):
            tags = {names.TAG_ROLE: names.ROLE_TRIAL, names.TAG_STAGE: names.STAGE_THRESHOLD, names.TAG_ENV: env_id,
                    names.TAG_METHOD: "vanilla" if p == 1.0 else "subsample", names.TAG_P: str(p),
                    names.TAG_SEED: str(seed), names.TAG_TRIAL_ID: f"t{p}-{seed}", names.TAG_PARENT: stage.info.run_id,
                    names.TAG_TRIAL_STATUS: names.STATUS_COMPLETED}
            run = client.create_run(exp_id, run_name=f"t{p}-{seed}", tags=tags)
            values = seed_run(window).histories[EVAL_RETURN].values
            client.log_batch(run.info.run_id, metrics=[Metric(EVAL_RETURN, float(v), 0, int(s))
                                                       for s, v in zip(STEPS, values)]
                             + [Metric(ENV_STEPS, float(s), 0, int(s)) for s in STEPS])
            client.set_terminated(run.info.run_id)
    client.set_terminated(stage.info.run_id)
    return exp_id, stage.info.run_id


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    root = tmp_path_factory.mktemp("caps")
    uri = new_store(root / "mlflow.db")
    return root, uri


def report_of(store: tuple[Path, str], experiment: str, env_id: str, finals: dict[float, list[list[float]]],
              stage_params: dict[str, str] | None = None, max_seeds: int | None = 20):  # type: ignore[no-untyped-def]
    root, uri = store
    client = MlflowClient(uri)
    ids = log_study(client, root, experiment, env_id, finals, stage_params)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = write_report(experiment, uri, root / experiment, max_seeds=max_seeds)
    return result, result.report_path.read_text(), ids


def test_the_report_of_the_inverted_pendulum_case(store: tuple[Path, str]) -> None:
    """Inferred range stated, the paper's column only where the paper ran the environment, no bare n/a."""
    result, text, _ = report_of(store, "ip", IP, {1.0: [[1000.0] * 5] * 5, 0.5: [[1000.0] * 5] * 5})
    env = result.analysis.envs[IP]
    assert env.verdicts[(0.5, EVAL_RETURN)].verdict is Verdict.INCONCLUSIVE
    assert "return range 0 to 1000 (inferred: time limit 1000 steps x reward per step in [0, 1]; ceiling guard on)" in text
    summary_line = next(line for line in text.splitlines() if line.startswith(f"| {IP} |"))
    assert summary_line.endswith("| n/a (not an environment of the paper) |")
    assert "verdict at the paper's p" not in text and "the paper's p*" not in text
    # The seeds needed of the capped return: the guard's figure, flagged above the plan's 20; no bare n/a.
    (criteria,) = criteria_paths(result.analysis, root_of(result))  # every criterion's row is in its own file
    criteria_text = criteria.read_text()
    row = next(line for line in criteria_text.splitlines() if line.startswith("| 0.5 | eval_return | final_return |"))
    assert row.split(" | ")[8] == f"{after_design(env)} / {after_design(env)}, above the plan's maximum of 20"
    assert NA_LEGEND in criteria_text and f"]({criteria.name})" in text
    summary = json.loads(result.summary_path.read_text())["envs"][IP]
    assert summary["paper_p_star"] is None and summary["return_range"] == [0.0, 1000.0]
    assert summary["return_range_source"].startswith("inferred: time limit 1000 steps")
    assert headline(env) == f"p* = {env.p_star:g}"  # a baseline that learned: the usual headline
    # The paper's environments keep the column (tests/test_report.py reports CartPole-v1 with it).
    assert paper_cell(replace(env, env_id="CartPole-v1")) == "0.75"


def root_of(result) -> Path:  # type: ignore[no-untyped-def]
    return result.report_path.parent


def after_design(env) -> int:  # type: ignore[no-untyped-def]
    return env.verdicts[(0.5, EVAL_RETURN)].criteria[0].seeds_design.n


def test_a_declared_range_reaches_the_report_from_the_stage_run(store: tuple[Path, str]) -> None:
    result, text, _ = report_of(store, "ip-declared", IP, {1.0: [[900.0] * 5] * 3, 0.5: [[900.0] * 5] * 3},
                                {PARAM_RETURN_RANGE: json.dumps([0, 900]), "env_kwargs": str({"max_episode_steps": 900})})
    assert result.analysis.envs[IP].facts.return_range == (0.0, 900.0)
    assert "return range 0 to 900 (declared by the study; ceiling guard on)" in text


def test_seeds_needed_beyond_the_cap_or_never_are_said_so() -> None:
    assert seeds_text(SeedsNeeded(None, "more than 100 seeds per side for 80% power to show equivalent")) == ">100"
    assert seeds_text(SeedsNeeded(None, "the ceiling guard needs more than the cap of seeds at the bound")) == ">100"
    assert seeds_text(SeedsNeeded(None, "the estimate lies on the margin's edge: no number of seeds settles it")) \
        == "never (the estimate lies on the margin's edge: no number of seeds settles it)"
    assert seeds_text(SeedsNeeded(12, "")) == "12" and seeds_text(None) == "-"


def test_a_baseline_that_does_not_beat_random_has_no_p_star(store: tuple[Path, str]) -> None:
    """MountainCar-v0 at -200 (its random policy's return too): the headline says so instead of p* = 1."""
    result, text, _ = report_of(store, "mc", "MountainCar-v0", {1.0: [[-200.0] * 5] * 3, 0.5: [[-200.0] * 5] * 3})
    env = result.analysis.envs["MountainCar-v0"]
    assert env.p_star == 1.0  # the walk's number, kept in summary.json beside the reason
    assert headline(env) == ("no p*: the baseline does not beat the random policy (final return -200, "
                             "random -200)")
    assert f"- {headline(env)}: every p is compared with a baseline that learned nothing" in text
    row = next(line for line in text.splitlines() if line.startswith("| MountainCar-v0 |"))
    assert row.startswith("| MountainCar-v0 | none: the baseline does not beat the random policy")
    assert "learning target return none (the baseline does not beat the random policy" in text
    assert json.loads(result.summary_path.read_text())["envs"]["MountainCar-v0"]["no_p_star"].startswith("the baseline")


def test_the_console_final_return_is_the_reports(store: tuple[Path, str], capsys: pytest.CaptureFixture[str]) -> None:
    """The issue's case: p = 1's last evaluation fell (100 four times, then 40: last 40, final-window mean 88)
    while p = 0.75 stayed at 70. The last evaluation ranked 0.75 above 1; the report's statistic, which the
    console now prints, ranks 1 above 0.75."""
    from study.stages.threshold import print_final_returns

    from analysis.loader import load_threshold_runs

    root, uri = store
    client = MlflowClient(uri)
    exp_id, stage_id = log_study(client, root, "console", IP, {1.0: [[100.0, 100.0, 100.0, 100.0, 40.0]] * 3,
                                                             0.75: [[70.0] * 5] * 3})
    print_final_returns(uri, exp_id, stage_id)
    out = capsys.readouterr().out
    assert "in the last 20% of training" in out
    rows = {line.split()[0]: float(line.split()[1]) for line in out.splitlines() if line.startswith("  p=")}
    loaded = load_threshold_runs(client, client.get_experiment(exp_id), stage_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        analysis = analyse(loaded.runs, {IP: EnvFacts(10.0, 1)})  # the report's analysis of the same runs
    values = analysis.envs[IP].criterion_values[(EVAL_RETURN, "final_return")][1]
    assert rows == {"p=1": pytest.approx(float(np.mean(values[1.0]))), "p=0.75": pytest.approx(float(np.mean(values[0.75])))}
    assert rows["p=1"] == pytest.approx(88.0) and rows["p=1"] > rows["p=0.75"]


def test_the_console_progress_says_why_there_is_no_return_yet() -> None:
    """A trial that has reported no evaluation yet: the status and end lines say so, no bare n/a."""
    from study.progress import StageProgress

    lines: list[str] = []
    trial = SimpleNamespace(trial_id="t0", status="RUNNING", config={"seeds": [0, 1]},
                            last_result={"env_steps": 1400.0})
    progress = StageProgress("threshold", 1, 2800, lambda t: "p=1, seeds [0, 1]", printer=lines.append)
    progress.on_trial_complete(0, [trial], trial)
    assert len(lines) == 2 and not any("n/a" in line for line in lines)
    assert "eval_return none (no evaluation reported) at 1.4k steps" in lines[0]
    assert "best seed-mean eval_return none yet (no evaluation reported)" in lines[1]


def test_the_plan_prints_the_return_range_the_analysis_will_use(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from study.run import plan, print_plan

    def printed(env_id: str, extra: str = "") -> str:
        path = tmp_path / f"{env_id}.py"
        path.write_text(f'STUDY = {{"name": "x", "env_id": "{env_id}", "preset": None, {extra}\n'
                        '         "threshold": {"p_grid": [1.0, 0.5], "seeds": [0, 1, 2], "budget_steps": 14000}}\n')
        spec = load_study(path)
        print_plan(spec, plan(spec, ("threshold",)))
        return next(line for line in capsys.readouterr().out.splitlines() if line.startswith("  return range:"))

    assert printed(IP) == "  return range: 0 to 1000 (inferred: time limit 1000 steps x reward per step in [0, 1])"
    assert printed(IP, '"return_range": [0, 990],') == "  return range: 0 to 990 (declared)"
    assert printed("HalfCheetah-v5").startswith("  return range: none known (no per-step reward bound is known for "
                                                "HalfCheetah-v5); declare \"return_range\"")
