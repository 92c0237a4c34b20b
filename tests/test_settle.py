"""Settleability from the p = 1 seeds alone (analysis/settle.py) and the all-metric p* on the settleable
criteria (analysis/walk.py): the design figure, the gate, and a seeded simulation that the rule does not
raise the false "equivalent" rate, with its positive control."""

from __future__ import annotations

import math
import warnings

import numpy as np

from analysis import ThresholdWarning, analyse
from analysis.criteria import SCALE_DIFFERENCE, CriterionSpec, judge
from analysis.model import Harm, Verdict
from analysis.settle import design_seeds, is_settleable
from threshold_helpers import FACTS, ENV, synthetic_runs

ALPHA = 0.0125


def bound(rate: float, studies: int) -> float:
    return rate + 3.0 * math.sqrt(rate * (1.0 - rate) / studies)


def spec(margin: float = 1.0) -> CriterionSpec:
    return CriterionSpec("entropy", "level_tail", "tail", SCALE_DIFFERENCE, Harm.BOTH, margin)


def test_the_design_figure_grows_with_the_baseline_spread_and_flags_the_plan() -> None:
    rng = np.random.default_rng(0)
    x = rng.standard_normal(20)
    small, large = design_seeds(spec(), 0.3 * x, ALPHA), design_seeds(spec(), 3.0 * x, ALPHA)
    assert small.n is not None and small.n <= 20 and is_settleable(small, 20)
    assert large.n is None or large.n > 20
    assert not is_settleable(large, 20) and is_settleable(large, None)
    assert design_seeds(spec(), x[:2], ALPHA).n is None
    assert design_seeds(CriterionSpec("kl", "level_tail", "tail", SCALE_DIFFERENCE, Harm.BOTH, 1.0,
                                      not_decidable="no window"), x, ALPHA).n is None


def test_choosing_by_the_baseline_alone_does_not_raise_the_false_equivalent_rate() -> None:
    # One criterion at its margin's edge (true difference = M), 20 seeds a side, the SD drawn per study
    # so that the rule keeps it in about half the studies: a false "equivalent" that is also kept happens
    # no more often than a false "equivalent" without the rule (both <= alpha).
    rng = np.random.default_rng(1)
    studies = 800
    kept_false = all_false = kept = 0
    for _ in range(studies):
        sd = rng.choice([0.6, 1.6])
        x1, xp = sd * rng.standard_normal(20), 1.0 + sd * rng.standard_normal(20)
        ok = is_settleable(design_seeds(spec(), x1, ALPHA), 20)
        eq = judge(spec(), xp, x1, ALPHA, plan=False).verdict is Verdict.EQUIVALENT
        kept += ok
        kept_false += ok and eq
        all_false += eq
    assert 0.3 < kept / studies < 0.7
    assert kept_false <= all_false and kept_false / studies <= bound(ALPHA, studies)
    assert all_false / studies <= bound(ALPHA, studies)


def test_positive_control_an_unsettleable_criterion_no_longer_blocks_the_all_metric_answer() -> None:
    # Two criteria truly equal at p and p = 1: a settleable one (SD 0.2 margins) and one no plan of 20
    # settles (SD 2 margins). Requiring both claims equivalence almost never; the settleable gate often.
    rng = np.random.default_rng(2)
    studies = 300
    both = settleable_only = 0
    for _ in range(studies):
        a1, ap = 0.2 * rng.standard_normal(20), 0.2 * rng.standard_normal(20)
        b1, bp = 2.0 * rng.standard_normal(20), 2.0 * rng.standard_normal(20)
        va = judge(spec(), ap, a1, ALPHA, plan=False).verdict is Verdict.EQUIVALENT
        vb = judge(spec(), bp, b1, ALPHA, plan=False).verdict is Verdict.EQUIVALENT
        keep_b = is_settleable(design_seeds(spec(), b1, ALPHA), 20)
        both += va and vb
        settleable_only += va and (vb or not keep_b)
    assert both / studies < 0.05 and settleable_only / studies > 0.9


def test_the_walk_gives_p_star_both_ways() -> None:
    runs = synthetic_runs(7, n_seeds=10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        planned = analyse(runs, FACTS, max_seeds=10).envs[ENV]
        free = analyse(runs, FACTS).envs[ENV]
    assert free.p_star_settleable is None and all(ok for ok, _ in free.settle.values())
    assert planned.p_star_settleable is not None and planned.p_star_settleable <= planned.p_star
    assert set(planned.settle) <= set(planned.criterion_values)
    # Every criterion left out of the gate is named with a design figure above the plan's 10 (or none).
    for ok, design in planned.settle.values():
        assert ok == (design.n is not None and design.n <= 10)
