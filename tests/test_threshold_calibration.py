"""Calibration on simulated studies: how often the rule claims equivalence, and how often it sees a drop.

Monte-Carlo bound: a rate whose true value is at most alpha, estimated from N independent studies, lies
below alpha + 3 sqrt(alpha (1 - alpha) / N) with probability 0.9987 (normal approximation of the
binomial), so a correct rule fails one of these tests about once in 700 runs; the seeds are fixed, so
in practice the outcome is fixed too. Criterion-level simulations go through ``judge`` with the spec
``analyse`` builds for the final return of an environment without a return bound (margin 10% of the
baseline's seed mean over random 0, SD floor a tenth of it; checked against ``analyse`` below); whole
studies go through ``analyse``.

Beside the new rule each simulation applies, to the same samples, a rule that never decides (it meets
every "at most alpha" bound; the positive controls are what it fails) and the wrong rules a bound should
catch: the first rule's margin (it grew with the seed SD) and the rule's own interval with a normal
instead of a t quantile. A cell where a wrong rule is not 3 Monte-Carlo SEs beyond the bound on those
samples is labelled a level check for it.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from analysis import Harm, ThresholdWarning, Verdict, analyse, criterion_power, seeds_needed
from analysis.criteria import judge
from analysis.margins import Margins
from benchmarks.calibration_shapes import level_spec, never_decide, new_rule, tally
from benchmarks.threshold_calibration import (
    EDGE_RULES, eval_only_study, first_rule, grid_study, return_rates, return_spec,
)
from benchmarks.threshold_calibration import ENV as SIM_ENV
from benchmarks.threshold_calibration import FACTS as SIM_FACTS
from threshold_helpers import ENV, EVAL_RETURN, FACTS, synthetic_runs

ALPHA = 0.05


def mc_bound(rate: float, studies: int) -> float:
    return rate + 3.0 * math.sqrt(rate * (1.0 - rate) / studies)


RULES = EDGE_RULES  # new, never, first (the first rule's margin), z (a normal quantile): benchmarks/threshold_calibration.py


def test_the_simulated_return_spec_is_the_one_analyse_builds() -> None:
    rng = np.random.default_rng(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        for n, sd in ((3, 0.04), (5, 0.2), (10, 0.001)):  # the last one below the SD floor
            finals = {1.0: rng.normal(100.0, 100.0 * sd, n), 0.9: rng.normal(92.0, 100.0 * sd, n)}
            got = analyse(eval_only_study(finals), SIM_FACTS, looks=1).envs[SIM_ENV].verdicts[(0.9, EVAL_RETURN)]
            ours = judge(return_spec(finals[1.0]), finals[0.9], finals[1.0], ALPHA, plan=False)
            c = got.deciding
            assert (ours.verdict, ours.sd_floor) == (c.verdict, c.sd_floor)
            assert (ours.margin, ours.ci_low, ours.ci_high) == pytest.approx((c.margin, c.ci_low, c.ci_high))


@pytest.mark.parametrize("n", [3, 5, 10])
@pytest.mark.parametrize("sd", [0.04, 0.2])
def test_a_drop_at_the_margin_is_called_equivalent_at_most_alpha_often(n: int, sd: float) -> None:
    # The hardest case for a false claim: the true drop sits exactly on the margin (10%).
    z_contrast = (n, sd) == (3, 0.04)
    studies = 5000 if z_contrast else 1500
    limit = mc_bound(ALPHA, studies)
    r = return_rates(n, sd, 0.10, studies, seed=100 * n + int(sd * 100),
                     rules=RULES if z_contrast else {k: v for k, v in RULES.items() if k != "z"})
    assert r.eq("new") <= limit, r.eq("new")
    # Contrast with the first rule in every cell (its margin of 4 seed SDs is wider than 10% at both SDs).
    assert r.eq("first") - 3 * r.se("first") > limit, r.eq("first")
    # Contrast with the z quantile at 3 seeds of SD 4% (5000 studies); in the other cells (3 seeds at SD 20%:
    # 0.082 +- 0.007 in 1500 studies; 5 seeds 0.063-0.068, 10 seeds about 0.053) it is within 3 SE of the
    # bound at a test's size: level checks for it.
    if z_contrast:
        assert r.eq("z") - 3 * r.se("z") > limit, (r.eq("z"), r.se("z"), limit)
    # Positive control: no drop, at the seed count the plan's design figure gives for 80% power (3 seeds at
    # SD 4%, 51 at SD 20%). Simulated it is 0.82-0.85 at 51 seeds but 0.73-0.77 at 3 (500 studies,
    # benchmarks/threshold_calibration.py table 4: the plug-in power is a little optimistic at 3 seeds), so
    # the control asks for 0.65, 3 SE below that, in 200 studies.
    design = seeds_needed(0.0, 0.1, sd, sd, Harm.DECREASE, ALPHA).n
    assert design is not None
    control = return_rates(design, sd, 0.0, 200, seed=n + int(sd * 100), rules={"new": new_rule, "never": never_decide})
    assert control.eq("new") >= 0.65 > control.eq("never"), control.eq("new")


@pytest.mark.parametrize("n", [3, 5])
def test_noise_too_large_for_the_seeds_never_turns_into_equivalence(n: int) -> None:
    # No true difference, but seed noise far too large for n seeds. A level criterion (two-sided, margin
    # 0.1, seed SD 0.3) then cannot fit its interval in the margin: equivalence at most alpha often
    # (in fact almost never), "inconclusive" instead; the first rule's margin of 4 seed SDs called it
    # equivalent in most studies (contrast).
    studies = 1000
    rng = np.random.default_rng(7 + n)
    spec = level_spec(Harm.BOTH, 0.1)
    level = tally(((spec, rng.normal(0.0, 0.3, n), rng.normal(0.0, 0.3, n)) for _ in range(studies)), ALPHA,
                  {"new": new_rule, "first": first_rule})
    assert level.eq("new") <= mc_bound(ALPHA, studies)
    assert level.rate("new", Verdict.INCONCLUSIVE) > 0.95
    assert level.eq("first") - 3 * level.se("first") > mc_bound(ALPHA, studies), level.eq("first")
    # The return criterion is one-sided: at no true drop its claim "not worse by more than the margin"
    # is true, and it is made as often as the one-sided test's power, which falls towards alpha as the
    # noise grows (the first rule's rate rose towards 100% instead). Never deciding fails the fall.
    rates, first = [], []
    for sd in (0.1, 0.5, 2.0):
        r = return_rates(n, sd, 0.0, 600, seed=17 + n + int(10 * sd), rules={"new": new_rule, "first": first_rule})
        rates.append(r.eq("new"))
        first.append(r.eq("first"))
        assert r.diff("new") <= mc_bound(ALPHA, 600)
    assert rates[0] > rates[1] > rates[2], rates
    power = criterion_power(0.0, 0.1, 2.0, 2.0, n, Harm.DECREASE, ALPHA)
    assert rates[2] <= mc_bound(power, 600)
    assert first[2] - 3 * math.sqrt(first[2] * (1 - first[2]) / 600) > mc_bound(power, 600), first  # contrast
    assert criterion_power(0.0, 0.1, 2.0, 2.0, n, Harm.DECREASE, ALPHA) < ALPHA + 0.01


def test_a_drop_well_beyond_the_margin_is_called_different_in_most_studies() -> None:
    # A detection test (never deciding: never): a 30% drop, 10 seeds, SD 10%.
    studies = 1000
    r = return_rates(10, 0.1, 0.3, studies, seed=11, rules={"new": new_rule, "never": never_decide})
    assert r.diff("new") > 0.9 > r.diff("never")
    assert r.eq("new") == 0.0
    # And more seeds see it more often (the first rule saw it less often with more seeds).
    rates = [return_rates(n, 0.2, 0.3, 500, seed=12 + n, rules={"new": new_rule}).diff("new") for n in (3, 5, 10)]
    assert rates[0] < rates[1] < rates[2], rates


def test_small_noise_and_no_difference_finds_every_p_equivalent() -> None:
    studies = 12
    found = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        for seed in range(studies):
            found += analyse(synthetic_runs(500 + seed, n_seeds=10), FACTS).envs[ENV].p_star == 0.5
    assert found == studies


def test_the_walk_claims_a_p_past_the_margin_at_most_alpha_often() -> None:
    # p = 1, 0.9, 0.8 have no drop; p = 0.7 loses exactly the margin (10% of the gap over random 0), the
    # hardest case. "p* <= 0.7" is the false claim; fixed-sequence testing bounds it by alpha with no
    # correction for the three steps of the walk. A level check through analyse (the big version is
    # benchmarks/threshold_calibration.py's table 2); the positive control is that the walk gets down to
    # p = 0.7 at all.
    studies, false, reached = 120, 0, 0
    rng = np.random.default_rng(3)
    drops = {1.0: 0.0, 0.9: 0.0, 0.8: 0.0, 0.7: 0.1}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        for _ in range(studies):
            env = analyse(grid_study(drops, 5, 0.02, rng), SIM_FACTS, Margins()).envs[SIM_ENV]
            false += env.p_star <= 0.7
            reached += env.p_star == 0.8
    assert false / studies <= mc_bound(ALPHA, studies), false  # 0.05 + 0.060
    assert (false + reached) / studies > 0.9, reached  # the walk does get down to p = 0.7 (not vacuous)
