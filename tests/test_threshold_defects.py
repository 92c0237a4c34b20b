"""One test per defect of the old rule (the threshold-answer issue), each failing on the old behaviour."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from analysis.margins import ENV_FACTS, EnvFacts, env_facts
from analysis import History, RunKey, SeedRun, Span, ThresholdWarning, Verdict, analyse, final_return
from threshold_helpers import ENV, FACTS, synthetic_runs
from trainables.ppo.metrics import EVAL_RETURN


def eval_only_runs(env_id: str, finals: dict[float, list[float]], n_evals: int = 10) -> dict[RunKey, SeedRun]:
    """Runs holding only eval_return: each seed's evaluations all equal its given final return (the
    other metrics are absent, so only the final_return criterion is judged)."""
    steps = np.linspace(10_000.0, 100_000.0, n_evals)
    return {RunKey(env_id, p, s): SeedRun({EVAL_RETURN: History(steps, np.full(n_evals, value))})
            for p, values in finals.items() for s, value in enumerate(values)}


def judge_return(runs: dict[RunKey, SeedRun], facts: dict[str, EnvFacts], env_id: str, p: float):  # type: ignore[no-untyped-def]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        return analyse(runs, facts).envs[env_id].verdicts[(p, EVAL_RETURN)]


def test_a_collapsing_p_does_not_widen_any_other_margin() -> None:
    # The old rule pooled the seed SD over every p group, so one collapsing p widened every margin.
    runs = synthetic_runs(4, n_seeds=5, ps=(1.0, 0.9, 0.5))
    rng = np.random.default_rng(0)
    for key in [k for k in runs if k.p == 0.5]:  # p = 0.5 collapses in some seeds: huge spread
        h = runs[key].histories[EVAL_RETURN]
        runs[key] = SeedRun({**runs[key].histories, EVAL_RETURN: History(h.steps, h.values * rng.uniform(0, 1))})
    without = {k: v for k, v in runs.items() if k.p != 0.5}
    a = judge_return(runs, FACTS, ENV, 0.9).deciding
    b = judge_return(without, FACTS, ENV, 0.9).deciding
    assert (a.margin, a.ci_low, a.ci_high, a.verdict) == (b.margin, b.ci_low, b.ci_high, b.verdict)
    assert a.verdict is Verdict.EQUIVALENT
    assert judge_return(runs, FACTS, ENV, 0.5).verdict is not Verdict.EQUIVALENT


def test_the_demo_study_drop_of_103_is_not_called_equivalent() -> None:
    # The demo study: p = 0.5 "agreed" on return with D = -103 (CI [-140, -71]) because M was 233.
    base = [480.0, 500.0, 455.0, 490.0, 470.0]
    low = [v - 103.0 + d for v, d in zip(base, (-12.0, 20.0, -25.0, 10.0, 7.0))]
    facts = {"CartPole-v1": env_facts("CartPole-v1")}
    v = judge_return(eval_only_runs("CartPole-v1", {1.0: base, 0.5: low}), facts, "CartPole-v1", 0.5)
    assert v.estimate == pytest.approx(-103.0)
    assert v.margin == pytest.approx(0.1 * (np.mean(base) - ENV_FACTS["CartPole-v1"].random_return))  # 45.5
    assert v.ci[1] < -v.margin and v.verdict is Verdict.DIFFERENT


def test_noise_widens_the_interval_into_inconclusive_never_into_equivalent() -> None:
    # Hopper-like noise (seed SD 20% of the mean), 5 seeds, a true 30% drop. The old margin grew with
    # the SD and called it "agrees" in 90% of studies; now the rule may be unsure but never agrees.
    rng = np.random.default_rng(1)
    verdicts = []
    for _ in range(40):
        base = list(rng.normal(1000.0, 200.0, 5))
        low = list(rng.normal(700.0, 140.0, 5))
        v = judge_return(eval_only_runs("Hopper-v5", {1.0: base, 0.8: low}), {"Hopper-v5": env_facts("Hopper-v5")},
                         "Hopper-v5", 0.8)
        verdicts.append(v.verdict)
    assert Verdict.EQUIVALENT not in verdicts
    assert verdicts.count(Verdict.DIFFERENT) + verdicts.count(Verdict.INCONCLUSIVE) == 40


def test_each_evaluation_counts_once_however_long_it_was_held() -> None:
    # Old stores repeated the last evaluation at every update, so a value held long weighed more. Now
    # the history holds each evaluation once at its own env_steps and the final return is their mean.
    budget = 100_000.0
    steps = np.array([10_000.0, 50_000.0, 80_000.0, 99_000.0, 100_000.0])
    values = np.array([5.0, 50.0, 0.0, 100.0, 100.0])
    run = SeedRun({EVAL_RETURN: History(steps, values)})
    assert final_return(run, Span(0.8 * budget, budget), random_return=0.0) == (pytest.approx(200.0 / 3), 3)
    # Through the analysis: the same per-seed value and 3 evaluations per seed.
    runs = {RunKey(ENV, p, s): SeedRun({EVAL_RETURN: History(steps, values + s)}) for p in (1.0, 0.9)
            for s in range(3)}
    c = judge_return(runs, FACTS, ENV, 0.9).deciding
    assert c.values_p == (3, 3) and c.values_baseline == (3, 3)
    assert c.estimate == pytest.approx(0.0)


def test_negative_returns_get_a_margin_from_the_gap_over_random() -> None:
    # Acrobot: baseline -80, random about -497. "10% of |baseline|" gave a margin of 8; the gap gives 41.7.
    facts = {"Acrobot-v1": env_facts("Acrobot-v1")}
    spread = [-3.0, 1.0, 2.0, -1.0, 1.0]
    finals = {1.0: [-80.0 + d for d in spread], 0.9: [-100.0 + d for d in spread],
              0.8: [-150.0 + d for d in spread]}
    runs = eval_only_runs("Acrobot-v1", finals)
    close, far = judge_return(runs, facts, "Acrobot-v1", 0.9), judge_return(runs, facts, "Acrobot-v1", 0.8)
    assert close.margin == pytest.approx(0.1 * (-80.0 - ENV_FACTS["Acrobot-v1"].random_return))
    assert close.margin == pytest.approx(41.708)
    assert close.verdict is Verdict.EQUIVALENT  # 20 worse: within 41.7
    assert far.verdict is Verdict.DIFFERENT  # 70 worse: beyond it
    # A baseline no better than random has no return margin: not decidable (no number of seeds
    # settles it), said so.
    runs = eval_only_runs("Acrobot-v1", {1.0: [-500.0, -499.0, -498.0], 0.9: [-500.0] * 3})
    v = judge_return(runs, facts, "Acrobot-v1", 0.9)
    assert v.verdict is Verdict.NOT_DECIDABLE and "does not beat the random policy" in v.deciding.note
