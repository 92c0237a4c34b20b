"""seeds_needed against known power calculations and against simulation."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from analysis import SEEDS_CAP, Harm, ThresholdWarning, Verdict, analyse, criterion_power, seeds_needed
from analysis.criteria import SCALE_DIFFERENCE, CriterionSpec, judge
from threshold_helpers import ENV, EVAL_RETURN, FACTS, synthetic_runs


def test_one_sided_case_matches_the_textbook_sample_size() -> None:
    # Two-sample one-sided t test, d = 0.5, alpha = 0.05, power 0.8: 51 per group (G*Power's exact
    # noncentral t answer; Cohen 1988, Table 2.4.1, gives 50 from the normal approximation). As a
    # non-inferiority question: margin 1, true difference -0.5, SD 1 on both sides -> shift 0.5 SD.
    needed = seeds_needed(-0.5, 1.0, 1.0, 1.0, Harm.DECREASE, alpha=0.05)
    assert needed.n == 51
    assert criterion_power(-0.5, 1.0, 1.0, 1.0, 50, Harm.DECREASE, 0.05) < 0.8
    assert criterion_power(-0.5, 1.0, 1.0, 1.0, 51, Harm.DECREASE, 0.05) >= 0.8
    assert "80% power to show equivalent if the true difference is -0.5" in needed.note
    # The same for variability, mirrored (an increase hurts).
    assert seeds_needed(0.5, 1.0, 1.0, 1.0, Harm.INCREASE, alpha=0.05).n == 51


def simulated_power(delta: float, margin: float, sd: float, n: int, harm: Harm, alpha: float, studies: int,
                    goal: Verdict, seed: int) -> float:
    """Fraction of simulated studies (n normal seeds per side) that the rule settles as goal: ``judge``
    with a difference spec as the analysis builds it (SD floor a tenth of the margin)."""
    rng = np.random.default_rng(seed)
    spec = CriterionSpec("entropy", "level_tail", "tail", SCALE_DIFFERENCE, harm, margin, 0.1 * margin)
    hits = 0
    for _ in range(studies):
        a, b = rng.normal(delta, sd, n), rng.normal(0.0, sd, n)
        hits += judge(spec, a, b, alpha, plan=False).verdict is goal
    return hits / studies


@pytest.mark.parametrize(("delta", "harm", "goal"), [
    (0.0, Harm.BOTH, Verdict.EQUIVALENT),          # TOST at the centre: the bound is least exact here
    (0.4, Harm.BOTH, Verdict.EQUIVALENT),
    (1.6, Harm.BOTH, Verdict.DIFFERENT),
    (-1.5, Harm.DECREASE, Verdict.DIFFERENT),
])
def test_seeds_needed_gives_the_power_it_promises(delta: float, harm: Harm, goal: Verdict) -> None:
    # A positive control by construction (a rule that never decides has power 0).
    margin, sd, alpha, studies = 1.0, 1.0, 0.05, 2500
    needed = seeds_needed(delta, margin, sd, sd, harm, alpha)
    assert needed.n is not None and goal.value in needed.note
    power = simulated_power(delta, margin, sd, needed.n, harm, alpha, studies, goal, seed=needed.n)
    mc = 3 * math.sqrt(0.8 * 0.2 / studies)  # 3 Monte-Carlo SDs of a rate near 0.8: 0.024
    computed = criterion_power(delta, margin, sd, sd, needed.n, harm, alpha)
    assert power >= 0.8 - mc, (needed, power)
    assert abs(power - computed) < 0.03, (power, computed)  # the noncentral t formula itself


def test_seeds_needed_says_when_no_number_of_seeds_settles_it() -> None:
    on_edge = seeds_needed(-1.0, 1.0, 1.0, 1.0, Harm.DECREASE, alpha=0.05)
    assert on_edge.n is None and "margin's edge" in on_edge.note
    near_edge = seeds_needed(-0.99, 1.0, 1.0, 1.0, Harm.DECREASE, alpha=0.05)
    assert near_edge.n is None and f"more than {SEEDS_CAP} seeds per side" in near_edge.note
    exact = seeds_needed(0.5, 1.0, 0.0, 0.0, Harm.BOTH, alpha=0.05)
    assert exact.n is None and "both SDs are 0" in exact.note


def test_inconclusive_criteria_in_an_analysis_carry_their_seeds_needed() -> None:
    runs = synthetic_runs(3, n_seeds=4, ps=(1.0, 0.9), return_sd=0.15)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        result = analyse(runs, FACTS, looks=2)
    c = result.envs[ENV].verdicts[(0.9, EVAL_RETURN)].deciding
    assert c.verdict is Verdict.INCONCLUSIVE
    again = seeds_needed(c.estimate, c.margin, c.sd_p, c.sd_baseline, c.harm, alpha=0.025)  # alpha / looks
    assert c.seeds_needed == again and again.n is not None and again.n > 4
    assert result.envs[ENV].verdicts[(0.9, EVAL_RETURN)].seeds_needed == again.n
