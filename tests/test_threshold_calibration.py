"""Calibration on simulated studies: how often the rule claims equivalence, and how often it sees a drop.

Monte-Carlo bound: a rate whose true value is at most alpha, estimated from N independent studies, lies
below alpha + 3 sqrt(alpha (1 - alpha) / N) with probability 0.9987 (normal approximation of the
binomial), so a correct rule fails one of these tests about once in 700 runs; the seeds are fixed, so
in practice the outcome is fixed too. Criterion-level simulations use the rule's own interval and
decision (difference_interval, decide: exactly what analyse applies to each criterion); whole studies go
through analyse.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from benchmarks.threshold_calibration import ENV as SIM_ENV
from benchmarks.threshold_calibration import FACTS as SIM_FACTS
from benchmarks.threshold_calibration import grid_study
from analysis.margins import Margins
from analysis import Harm, ThresholdWarning, Verdict, analyse, criterion_power, decide, difference_interval
from threshold_helpers import ENV, FACTS, synthetic_runs

ALPHA = 0.05


def mc_bound(rate: float, studies: int) -> float:
    return rate + 3.0 * math.sqrt(rate * (1.0 - rate) / studies)


def return_verdicts(n: int, sd: float, drop: float, studies: int, seed: int, alpha: float = ALPHA) -> list[Verdict]:
    """Final-return verdicts of simulated (p, baseline) pairs: baseline mean 1, random 0, so the margin
    is 0.1 x the baseline's seed mean; p's mean is 1 - drop; seed SD sd on both sides."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(studies):
        base, test = rng.normal(1.0, sd, n), rng.normal(1.0 - drop, sd, n)
        margin = 0.1 * float(np.mean(base))  # Margins().return_margin with random return 0
        ci = difference_interval(test, base, 1.0 - 2.0 * alpha)
        out.append(decide(ci.low, ci.high, margin, Harm.DECREASE))
    return out


@pytest.mark.parametrize("n", [3, 5, 10])
@pytest.mark.parametrize("sd", [0.04, 0.2])
def test_a_drop_at_the_margin_is_called_equivalent_at_most_alpha_often(n: int, sd: float) -> None:
    # The hardest case for a false claim: the true drop sits exactly on the margin (10%).
    studies = 3000
    rate = return_verdicts(n, sd, 0.10, studies, seed=100 * n + int(sd * 100)).count(Verdict.EQUIVALENT) / studies
    assert rate <= mc_bound(ALPHA, studies), rate  # 0.05 + 0.012


@pytest.mark.parametrize("n", [3, 5])
def test_noise_too_large_for_the_seeds_never_turns_into_equivalence(n: int) -> None:
    # No true difference, but seed noise far too large for n seeds. A level criterion (two-sided, margin
    # 0.1, seed SD 0.3) then cannot fit its interval in the margin: equivalence at most alpha often
    # (in fact almost never), "inconclusive" instead.
    studies = 2000
    rng = np.random.default_rng(7 + n)
    level = []
    for _ in range(studies):
        ci = difference_interval(rng.normal(0.0, 0.3, n), rng.normal(0.0, 0.3, n), 1.0 - 2.0 * ALPHA)
        level.append(decide(ci.low, ci.high, 0.1, Harm.BOTH))
    assert level.count(Verdict.EQUIVALENT) / studies <= mc_bound(ALPHA, studies)
    assert level.count(Verdict.INCONCLUSIVE) / studies > 0.95
    # The return criterion is one-sided: at no true drop its claim "not worse by more than the margin"
    # is true, and it is made as often as the one-sided test's power, which falls towards alpha as the
    # noise grows (the old rule's rate rose towards 100% instead).
    rates = []
    for sd in (0.1, 0.5, 2.0):
        verdicts = return_verdicts(n, sd, 0.0, studies, seed=17 + n + int(10 * sd))
        rates.append(verdicts.count(Verdict.EQUIVALENT) / studies)
        assert verdicts.count(Verdict.DIFFERENT) / studies <= mc_bound(ALPHA, studies)
    assert rates[0] > rates[1] > rates[2], rates
    assert rates[2] <= mc_bound(criterion_power(0.0, 0.1, 2.0, 2.0, n, Harm.DECREASE, ALPHA), studies)
    assert criterion_power(0.0, 0.1, 2.0, 2.0, n, Harm.DECREASE, ALPHA) < ALPHA + 0.01


def test_a_drop_well_beyond_the_margin_is_called_different_in_most_studies() -> None:
    studies = 2000
    verdicts = return_verdicts(10, 0.1, 0.3, studies, seed=11)  # 30% drop, 10 seeds, SD 10%
    assert verdicts.count(Verdict.DIFFERENT) / studies > 0.9
    assert verdicts.count(Verdict.EQUIVALENT) == 0
    # And more seeds see it more often (the old rule saw it less often with more seeds).
    rates = [return_verdicts(n, 0.2, 0.3, 1000, seed=12 + n).count(Verdict.DIFFERENT) for n in (3, 5, 10)]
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
    # correction for the three steps of the walk.
    studies, false, reached = 300, 0, 0
    rng = np.random.default_rng(3)
    drops = {1.0: 0.0, 0.9: 0.0, 0.8: 0.0, 0.7: 0.1}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        for _ in range(studies):
            env = analyse(grid_study(drops, 5, 0.02, rng), SIM_FACTS, Margins()).envs[SIM_ENV]
            false += env.p_star <= 0.7
            reached += env.p_star == 0.8
    assert false / studies <= mc_bound(ALPHA, studies), false  # 0.05 + 0.038
    assert (false + reached) / studies > 0.9, reached  # the walk does get down to p = 0.7 (not vacuous)
