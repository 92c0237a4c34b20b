"""Unit tests of the analysis with values worked out independently: by hand (t quantiles from a table),
or by a separate, simpler computation in the test (a quadratic's roots, a bisection on the binomial
distribution, a linear search over seed counts), never by the function under test.

They guard paths that before only the exact rebuild of the committed summaries (tests/test_results.py)
did, or no test at all (benchmarks/mutation.py plants a bug in each and shows which test catches it):
the return cap's tolerance, Fieller's check on the baseline mean, the per-metric walk, the design seeds
figure, the mechanism's aggregation, the Clopper-Pearson level, the deciding criterion, mean_ci's df,
the learning target, the raw level margin, the above-maximum flag, and the small rules around them.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import stats
from threshold_helpers import ENV, FACTS, synthetic_runs

from analysis import (
    CriterionResult,
    CriterionSpec,
    EnvFacts,
    Harm,
    History,
    Margins,
    MetricVerdict,
    RunKey,
    SeedRun,
    SeedsNeeded,
    Span,
    ThresholdAnalysis,
    Verdict,
    Windows,
    analyse,
    final_return,
    judge,
    window_values,
)
from analysis.criteria import SCALE_DIFFERENCE, SCALE_RATIO, Ceiling, deciding
from analysis.margins import ENV_FACTS
from analysis.mechanism import B_OVER_T, T_OVER_DEFF, mechanism, seed_mechanism
from analysis.statistics import (
    ceiling_excess,
    ceiling_seeds,
    clopper_pearson_upper,
    criterion_power,
    decide,
    degrees_of_freedom,
    difference_interval,
    holm,
    mean_ci,
    p_value_different,
    ratio_interval,
)
from analysis.summary import above_max
from analysis.walk import metric_verdict, metric_walks
from records.names import STATUS_DIVERGED
from trainables.ppo.metrics import (
    ENTROPY,
    EVAL_RETURN,
    GRAD_DESIGN_EFFECT,
    GRAD_NOISE_SCALE,
    GRAD_NOISE_SIGNAL,
    GRAD_NOISE_TRACE,
    GRAD_NOISE_TRACE_BLOCKS,
    KL,
    KL_AFTER,
    VALUE_BIAS,
)

# One-sided t quantiles t_{0.95, df} from a printed table (not from the code under test).
T95 = {3: 2.353363, 4: 2.131847, 8: 1.859548, 9: 1.833113}


# -- helpers that build results by hand -----------------------------------------------------------------

def result(name: str, verdict: Verdict, low: float = -0.1, high: float = 0.1, margin: float = 1.0,
           harm: Harm = Harm.BOTH, needed: int | None = None, design: int | None = None,
           metric: str = KL) -> CriterionResult:
    """A CriterionResult with what the walk, the deciding rule and the seeds figures read."""
    return CriterionResult(
        metric=metric, name=name, window=name.split("_")[-1], scale=SCALE_DIFFERENCE, harm=harm, verdict=verdict,
        estimate=(low + high) / 2, ci_low=low, ci_high=high, margin=margin, n_p=5, n_baseline=5, sd_p=1.0,
        sd_baseline=1.0, df=8.0, values_p=(10, 10), values_baseline=(10, 10),
        seeds_needed=None if needed is None and verdict is not Verdict.INCONCLUSIVE else SeedsNeeded(needed, "plug-in"),
        seeds_design=None if design is None and verdict is not Verdict.INCONCLUSIVE else SeedsNeeded(design, "design"))


def one_metric(metric: str, p: float, verdict: Verdict, name: str = "level_tail") -> MetricVerdict:
    c = result(name, verdict, metric=metric)
    return MetricVerdict(metric, p, verdict, c, (c,))


def cp_upper_by_bisection(k: int, n: int, alpha: float) -> float:
    """The rate r with P(Binomial(n, r) <= k) = alpha, by bisection on the binomial sum (math.comb)."""
    def cdf(r: float) -> float:
        return sum(math.comb(n, i) * r ** i * (1 - r) ** (n - i) for i in range(k + 1))
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if cdf(mid) > alpha else (lo, mid)
    return (lo + hi) / 2


def smallest_n_by_search(power_of_n, goal: float = 0.8, cap: int = 100) -> int | None:
    """The first n = 3, 4, ... whose power reaches goal (a plain linear search)."""
    for n in range(3, cap + 1):
        if power_of_n(n) >= goal:
            return n
    return None


def tost_design_power(margin: float, sd_p: float, sd_1: float, n: int, alpha: float, harm: Harm) -> float:
    """Power at a true difference of 0 with n seeds per side, from the textbook formulas: SE^2 =
    (sd_p^2 + sd_1^2) / n, Welch df, one-sided t tests at alpha against a noncentral t; two one-sided tests
    for ``both`` bounded by P1 + P2 - 1."""
    se = math.sqrt((sd_p ** 2 + sd_1 ** 2) / n)
    df = (sd_p ** 2 + sd_1 ** 2) ** 2 * (n - 1) / (sd_p ** 4 + sd_1 ** 4)
    one = float(stats.nct.sf(stats.t.ppf(1 - alpha, df), df, margin / se))
    return max(0.0, 2 * one - 1) if harm is Harm.BOTH else one


# -- item 3: the two paths no test guarded ---------------------------------------------------------------

def cartpole_return_spec() -> CriterionSpec:
    """The final-return spec the analysis builds for CartPole-v1 with a baseline at the cap."""
    facts, margins = ENV_FACTS["CartPole-v1"], Margins()
    low, high = facts.return_range
    margin = margins.eval_return * (500.0 - facts.random_return)
    return CriterionSpec(EVAL_RETURN, "final_return", "final", SCALE_DIFFERENCE, Harm.DECREASE, margin,
                         margins.resolution * margin, Ceiling(high, high - low, margins.resolution * margin))


def test_seeds_just_under_the_cap_count_as_at_it() -> None:
    """Seeds within the tolerance of the cap are at the cap: five of them cannot exclude that 45% of seeds
    collapse, so the guard sets the lower bound (about -228, not the t bound's -8); seeds beyond the
    tolerance are below the cap and were seen not to collapse, so the t bound stays."""
    spec = cartpole_return_spec()
    tol, alpha = spec.ceiling.tolerance, 0.05
    assert tol == pytest.approx(0.1 * 0.1 * (500 - 23.68))
    base = np.full(5, 500.0)
    just_under = np.full(5, 500.0 - tol / 2)
    r = judge(spec, just_under, base, alpha)
    excess = 1 - alpha ** (1 / 5)  # Clopper-Pearson with 0 of 5 below: 0.4507
    assert r.ci_low == pytest.approx(-tol / 2 - 500.0 * excess)
    assert r.ci_low < -220 and r.verdict is Verdict.INCONCLUSIVE
    # Beyond the tolerance: every seed is below the bound, the guard adds nothing to the t bound.
    beyond = np.full(5, 500.0 - 2 * tol)
    r2 = judge(spec, beyond, base, alpha)
    se = math.sqrt(2 * spec.sd_floor ** 2 / 5)  # both SDs at the floor; Welch df = 8
    assert r2.ci_low == pytest.approx(-2 * tol - T95[8] * se, rel=1e-5)
    assert r2.ci_low > -20


def test_the_ceiling_guard_by_hand_with_some_seeds_below() -> None:
    """Two of ten seeds below the cap: the guard is estimate - width x (CP upper(2, 10) - 2 / 10)."""
    spec = cartpole_return_spec()
    x_p = np.array([500.0] * 8 + [300.0, 350.0])
    base = np.full(10, 500.0)
    r = judge(spec, x_p, base, 0.05)
    cp = cp_upper_by_bisection(2, 10, 0.05)
    assert cp == pytest.approx(0.5069, abs=1e-4)
    assert r.ci_low == pytest.approx(-35.0 - 500.0 * (cp - 0.2), rel=1e-6)


def test_a_baseline_mean_at_or_below_zero_gives_an_unbounded_inconclusive_ratio() -> None:
    """Fieller's set is an interval only when the baseline mean is shown positive; a kl baseline whose
    seeds average below 0 gives (-inf, inf) and inconclusive, never a ratio read as different."""
    x_p = np.array([0.010, 0.012, 0.011, 0.009, 0.010])
    spec = CriterionSpec(KL, "level_tail", "tail", SCALE_RATIO, Harm.BOTH, math.log(1.5), 0.0005)
    for x_1 in (np.array([-0.010, -0.011, -0.009, -0.010, -0.012]),  # clearly below 0
                np.array([-0.002, 0.002, -0.001, 0.001, 0.0])):       # exactly 0
        iv = ratio_interval(x_p, x_1, 0.9, 0.0005)
        assert (iv.low, iv.high) == (-math.inf, math.inf)
        r = judge(spec, x_p, x_1, 0.05)
        assert r.verdict is Verdict.INCONCLUSIVE
        assert (r.ci_low, r.ci_high) == (-math.inf, math.inf)


def test_fieller_interval_by_the_quadratic() -> None:
    """With the baseline mean shown positive, the bounds are the roots of
    (m_1^2 - t^2 v_1) R^2 - 2 m_p m_1 R + (m_p^2 - t^2 v_p) = 0 (np.roots), on the log scale."""
    x_p = np.array([1.2, 1.5, 1.1, 1.4, 1.3])
    x_1 = np.array([1.0, 0.7, 1.3, 0.9, 1.1])
    m_p, m_1 = x_p.mean(), x_1.mean()
    v_p, v_1 = x_p.var(ddof=1) / 5, x_1.var(ddof=1) / 5
    df = (v_p + v_1) ** 2 / (v_p ** 2 / 4 + v_1 ** 2 / 4)
    t = stats.t.ppf(0.95, df)
    roots = np.sort(np.roots([m_1 ** 2 - t * t * v_1, -2 * m_p * m_1, m_p ** 2 - t * t * v_p]).real)
    iv = ratio_interval(x_p, x_1, 0.9)
    assert (iv.low, iv.high) == pytest.approx(tuple(np.log(roots)), rel=1e-9)
    assert iv.estimate == pytest.approx(math.log(1.3 / 1.0))
    spec = CriterionSpec(KL, "level_tail", "tail", SCALE_RATIO, Harm.BOTH, math.log(1.5))
    assert judge(spec, x_p, x_1, 0.05).estimate == pytest.approx(math.log(1.3))  # p over the baseline


# -- statistics by hand -------------------------------------------------------------------------------

def test_degrees_of_freedom_by_hand() -> None:
    # Equal counts: Welch-Satterthwaite (0.8 + 0.2)^2 / (0.8^2 / 4 + 0.2^2 / 4) = 1 / 0.17.
    assert degrees_of_freedom(0.8, 0.2, 5, 5) == pytest.approx(1 / 0.17)
    # Unequal counts: Hsu's min(n_p, n_1) - 1, whatever the variances.
    assert degrees_of_freedom(0.8, 0.2, 5, 10) == 4.0
    assert degrees_of_freedom(0.01, 0.5, 12, 7) == 6.0
    assert degrees_of_freedom(0.0, 0.0, 5, 5) == math.inf


def test_zero_spread_is_floored_not_certainty() -> None:
    """Two identical constant sides with an SD floor of 0.5: se = sqrt(2 x 0.25 / 3), df 4."""
    iv = difference_interval(np.ones(3), np.ones(3), 0.9, sd_floor=0.5)
    half = T95[4] * math.sqrt(2 * 0.25 / 3)
    assert (iv.estimate, iv.low, iv.high) == pytest.approx((0.0, -half, half), rel=1e-6)


def test_judge_uses_the_two_one_sided_level() -> None:
    """At one-sided alpha 0.05 the interval is the 90% t interval (t_{0.95}), p minus the baseline."""
    x_p, x_1 = np.array([1.0, 2.0, 3.0, 4.0, 5.0]), np.array([2.0, 3.0, 4.0, 5.0, 6.0])
    spec = CriterionSpec(ENTROPY, "level_tail", "tail", SCALE_DIFFERENCE, Harm.BOTH, 3.0)
    r = judge(spec, x_p, x_1, 0.05)
    se = math.sqrt(2.5 / 5 + 2.5 / 5)  # both variances 2.5; Welch df = 8
    assert r.estimate == -1.0
    assert (r.ci_low, r.ci_high) == pytest.approx((-1 - T95[8] * se, -1 + T95[8] * se), rel=1e-6)


def test_a_side_with_fewer_than_three_seeds_is_insufficient() -> None:
    spec = CriterionSpec(ENTROPY, "level_tail", "tail", SCALE_DIFFERENCE, Harm.BOTH, 3.0)
    for x_p, x_1 in ((np.array([1.0, 2.0]), np.arange(6.0)), (np.arange(6.0), np.array([1.0]))):
        assert judge(spec, x_p, x_1, 0.05).verdict is Verdict.INSUFFICIENT


def test_decide_by_the_table() -> None:
    m = 1.0
    cases = [  # (low, high, harm, verdict)
        (0.2, 1.5, Harm.INCREASE, Verdict.INCONCLUSIVE), (-3.0, 0.5, Harm.INCREASE, Verdict.EQUIVALENT),
        (1.2, 2.0, Harm.INCREASE, Verdict.DIFFERENT), (-1.5, 3.0, Harm.DECREASE, Verdict.INCONCLUSIVE),
        (-0.5, 3.0, Harm.DECREASE, Verdict.EQUIVALENT), (-3.0, -1.2, Harm.DECREASE, Verdict.DIFFERENT),
        (-0.5, 0.5, Harm.BOTH, Verdict.EQUIVALENT), (-0.5, 1.5, Harm.BOTH, Verdict.INCONCLUSIVE),
        (1.1, 1.5, Harm.BOTH, Verdict.DIFFERENT), (-2.0, -1.1, Harm.BOTH, Verdict.DIFFERENT),
    ]
    for low, high, harm, verdict in cases:
        assert decide(low, high, m, harm) is verdict, (low, high, harm)


def test_p_value_of_a_difference_by_hand() -> None:
    """decrease, estimate -0.5, se 0.2, margin 1: P(T_10 >= (-1 + 0.5) / 0.2 = -2.5) = 0.9843."""
    assert p_value_different(-0.5, 0.2, 10.0, 1.0, Harm.DECREASE) == pytest.approx(0.98428, abs=1e-4)
    # increase, estimate 1.5: P(T_10 >= 2.5) = 0.0157
    assert p_value_different(1.5, 0.2, 10.0, 1.0, Harm.INCREASE) == pytest.approx(0.015715, abs=1e-4)
    # both, estimate -1.5: the nearer side, P(T_10 >= 2.5)
    assert p_value_different(-1.5, 0.2, 10.0, 1.0, Harm.BOTH) == pytest.approx(0.015715, abs=1e-4)


def test_holm_step_down_by_hand() -> None:
    """alpha 0.1. Family of 4 (NaN not counted): 0.001 <= 0.025, then 0.04 > 0.0333 stops, so 0.045 and
    0.049 (each under its own threshold) are not rejected. Family of 5: 0.01 <= 0.02, 0.03 > 0.025."""
    assert holm([math.nan, 0.001, 0.04, 0.045, 0.049], 0.1) == [False, True, False, False, False]
    assert holm([0.01, 0.03, 0.04, 0.09, 0.5], 0.1) == [True, False, False, False, False]
    # Step-down, not Bonferroni: 0.02 <= 0.1 / 3, then 0.04 <= 0.05, then 0.06 <= 0.1.
    assert holm([0.06, 0.02, 0.04], 0.1) == [True, True, True]


def test_design_power_of_two_one_sided_tests_by_hand() -> None:
    """At a true difference of 0, power = 2 P(one side) - 1 with t_{1-alpha} (not t_{1-alpha/2})."""
    for n in (5, 12, 30):
        expected = tost_design_power(1.0, 1.0, 1.0, n, 0.05, Harm.BOTH)
        assert criterion_power(0.0, 1.0, 1.0, 1.0, n, Harm.BOTH, 0.05) == pytest.approx(expected, rel=1e-9)
        one = tost_design_power(1.0, 1.0, 1.5, n, 0.05, Harm.DECREASE)
        assert criterion_power(0.0, 1.0, 1.0, 1.5, n, Harm.DECREASE, 0.05) == pytest.approx(one, rel=1e-9)


def test_clopper_pearson_upper_by_the_binomial() -> None:
    for k, n in ((0, 5), (0, 20), (2, 10), (5, 12)):
        assert clopper_pearson_upper(k, n, 0.05) == pytest.approx(cp_upper_by_bisection(k, n, 0.05), abs=1e-9)
    assert clopper_pearson_upper(0, 5, 0.05) == pytest.approx(1 - 0.05 ** 0.2)  # 0.4507
    assert clopper_pearson_upper(3, 3, 0.05) == 1.0
    assert ceiling_excess(2, 10, 0.05) == pytest.approx(cp_upper_by_bisection(2, 10, 0.05) - 0.2, abs=1e-9)


def test_ceiling_seeds_by_a_linear_search() -> None:
    """Fewest n with width x (1 - alpha^(1/n)) < margin, found by trying n = 3, 4, ..."""
    for margin, width, alpha in ((47.6, 500.0, 0.05), (47.6, 500.0, 0.0125), (100.0, 500.0, 0.05), (10.0, 500.0, 0.05)):
        expected = next((n for n in range(3, 101) if width * (1 - alpha ** (1 / n)) < margin), None)
        assert ceiling_seeds(margin, width, alpha) == expected
    assert ceiling_seeds(47.6, 500.0, 0.05) == 30  # 500 x (1 - 0.05^(1/30)) = 47.4 < 47.6; 29 gives 48.9


def test_mean_ci_is_a_t_interval_with_n_minus_1_df() -> None:
    """[1, 2, 3, 4]: mean 2.5, SD 1.2910, t_{0.95, 3} = 2.3534: half width 1.5191."""
    mean, low, high = mean_ci([1.0, 2.0, 3.0, 4.0, math.nan], 0.9)
    half = T95[3] * math.sqrt(5 / 3) / 2
    assert (mean, low, high) == pytest.approx((2.5, 2.5 - half, 2.5 + half), rel=1e-6)


# -- per-seed reductions ----------------------------------------------------------------------------------

def test_window_values_include_both_ends() -> None:
    h = History(np.array([30.0, 0.0, 10.0, 20.0, 25.0]), np.array([4.0, 1.0, 2.0, 3.0, math.nan]))
    assert window_values(h, Span(10.0, 30.0)).tolist() == [2.0, 3.0, 4.0]
    assert window_values(h, Span(0.0, 10.0)).tolist() == [1.0, 2.0]


def test_final_return_is_the_mean_and_a_diverged_seed_is_random() -> None:
    h = {EVAL_RETURN: History(np.array([80.0, 90.0, 100.0]), np.array([0.0, 0.0, 90.0]))}
    assert final_return(SeedRun(h), Span(80.0, 100.0), -7.0) == (30.0, 3)  # mean; the median would be 0
    assert final_return(SeedRun(h, status=STATUS_DIVERGED), Span(80.0, 100.0), -7.0) == (-7.0, 0)


# -- margins -------------------------------------------------------------------------------------------

def test_margins_by_hand() -> None:
    m = Margins()
    facts = EnvFacts(random_return=20.0, action_dims=3)
    assert m.return_margin(100.0, 20.0) == pytest.approx(8.0)  # 0.1 x (100 - 20)
    assert m.level_margin(ENTROPY, facts, None) == pytest.approx(0.15)  # 0.05 per dimension x 3
    assert m.level_margin(VALUE_BIAS, facts, 50.0) == pytest.approx(2.5)  # 0.05 x 50
    assert m.level_margin(KL, facts, None) == pytest.approx(0.405465, abs=1e-6)  # log 1.5


def test_raw_level_margin_by_hand() -> None:
    """A factor margin in the metric's own units is (factor - 1) x the baseline level."""
    m, facts = Margins(), EnvFacts(random_return=0.0, action_dims=2)
    assert m.raw_level_margin(KL, facts, None, 0.02) == pytest.approx(0.01)
    assert m.raw_level_margin("critic_loss", facts, None, 4.0) == pytest.approx(2.0)
    assert math.isnan(m.raw_level_margin(KL, facts, None, -0.001))
    assert m.raw_level_margin(ENTROPY, facts, None, 5.0) == pytest.approx(0.1)  # additive: the level margin


# -- deciding criterion, metric verdicts and the walks -----------------------------------------------------

def test_the_deciding_criterion_reaches_furthest_into_harm() -> None:
    """Of three inconclusive criteria the one whose interval reaches furthest (in margins) decides; for a
    two-sided criterion that is the larger of |low| and |high|."""
    a = result("level_tail", Verdict.INCONCLUSIVE, -0.5, 1.2)                      # 1.2
    b = result("level_learning", Verdict.INCONCLUSIVE, -1.6, 0.3)                   # 1.6
    c = result("variability_tail", Verdict.INCONCLUSIVE, -9.0, 1.4, harm=Harm.INCREASE)  # 1.4 (low ignored)
    assert a.badness == pytest.approx(1.2) and b.badness == pytest.approx(1.6) and c.badness == pytest.approx(1.4)
    assert deciding([a, b, c], Verdict.INCONCLUSIVE) is b
    assert metric_verdict(KL, 0.9, (a, b, c)).deciding is b
    d = result("level_tail", Verdict.INCONCLUSIVE, -0.2, 1.7)
    assert deciding([b, d], Verdict.INCONCLUSIVE) is d  # |high| 1.7 beyond |low| 1.6


def test_a_kind_no_window_can_decide_keeps_the_metric_from_equivalent() -> None:
    nd = [result(f"level_{w}", Verdict.NOT_DECIDABLE) for w in ("tail", "learning")]
    eq = [result(f"variability_{w}", Verdict.EQUIVALENT) for w in ("tail", "learning")]
    assert metric_verdict(KL, 0.9, (*nd, *eq)).verdict is Verdict.NOT_DECIDABLE
    # One window that cannot decide is left to the other.
    assert metric_verdict(KL, 0.9, (nd[0], result("level_learning", Verdict.EQUIVALENT), *eq)).verdict \
        is Verdict.EQUIVALENT


def test_per_metric_walks_by_hand() -> None:
    """kl: equivalent at 0.9 and 0.7 but inconclusive at 0.8, so its walk stops at 0.8 with p* 0.9;
    entropy: equivalent everywhere, p* 0.7; eval_return: different at 0.9, p* 1. Each walk is the
    metric's own, not the all-metric row's."""
    ps = (0.9, 0.8, 0.7)
    table = {KL: (Verdict.EQUIVALENT, Verdict.INCONCLUSIVE, Verdict.EQUIVALENT),
             ENTROPY: (Verdict.EQUIVALENT,) * 3,
             EVAL_RETURN: (Verdict.DIFFERENT, Verdict.EQUIVALENT, Verdict.EQUIVALENT)}
    verdicts = {}
    for metric, row in table.items():
        for p, v in zip(ps, row):
            a = result("level_tail", Verdict.EQUIVALENT, metric=metric)
            b = result("level_learning", v, -1.5, 0.2, metric=metric)
            verdicts[(p, metric)] = MetricVerdict(metric, p, v, b if v is not Verdict.EQUIVALENT else a, (a, b))
    walks = metric_walks(ps, verdicts, tuple(table))
    assert (walks[KL].p_star, walks[KL].stop_p, walks[KL].stop_verdict) == (0.9, 0.8, Verdict.INCONCLUSIVE)
    assert walks[KL].stop_criterion == "level_learning"
    assert (walks[ENTROPY].p_star, walks[ENTROPY].stop_p) == (0.7, None)
    assert (walks[EVAL_RETURN].p_star, walks[EVAL_RETURN].stop_p) == (1.0, 0.9)


def test_metric_seeds_figures_by_hand() -> None:
    """A metric's plug-in and design figures are the largest over its inconclusive criteria, each from
    its own field; one criterion beyond the cap makes the metric's figure None."""
    a = result("level_tail", Verdict.INCONCLUSIVE, needed=30, design=12)
    b = result("level_learning", Verdict.INCONCLUSIVE, needed=8, design=15)
    v = MetricVerdict(KL, 0.9, Verdict.INCONCLUSIVE, a, (a, b))
    assert (v.seeds_needed, v.seeds_design) == (30, 15)
    c = result("variability_tail", Verdict.INCONCLUSIVE, needed=None, design=None)
    assert MetricVerdict(KL, 0.9, Verdict.INCONCLUSIVE, a, (a, b, c)).seeds_design is None


def test_design_figure_by_a_linear_search() -> None:
    """An inconclusive level: the design figure is the fewest seeds per side with 80% power to show
    equivalence at a true difference of 0 and the observed (floored) SDs, whatever the estimate."""
    x_p = np.array([0.3, 0.9, 0.1, 1.2, 0.5])
    x_1 = np.array([0.0, 0.4, -0.6, 0.8, -0.2])
    spec = CriterionSpec(ENTROPY, "level_tail", "tail", SCALE_DIFFERENCE, Harm.BOTH, 1.0, 0.1)
    r = judge(spec, x_p, x_1, 0.05)
    assert r.verdict is Verdict.INCONCLUSIVE and r.estimate == pytest.approx(0.52)
    sd_p, sd_1 = x_p.std(ddof=1), x_1.std(ddof=1)
    expected = smallest_n_by_search(lambda n: tost_design_power(1.0, sd_p, sd_1, n, 0.05, Harm.BOTH))
    assert r.seeds_design.n == expected
    # For a ratio of means, the SDs are those of the log of each mean: SD / mean.
    k_p, k_1 = np.array([1.0, 1.8, 0.6, 1.4, 1.2]), np.array([1.0, 0.5, 1.5, 0.8, 1.2])
    spec_r = CriterionSpec(KL, "level_tail", "tail", SCALE_RATIO, Harm.BOTH, math.log(1.5))
    r = judge(spec_r, k_p, k_1, 0.05)
    assert r.verdict is Verdict.INCONCLUSIVE
    e_p, e_1 = k_p.std(ddof=1) / k_p.mean(), k_1.std(ddof=1) / k_1.mean()
    assert r.seeds_design.n == smallest_n_by_search(
        lambda n: tost_design_power(math.log(1.5), e_p, e_1, n, 0.05, Harm.BOTH))


def test_design_figure_with_a_return_cap_needs_the_guard_seeds() -> None:
    """At CartPole's cap the design figure is at least the seeds the ceiling guard needs with every seed
    at the bound (30 at alpha 0.05: 500 x (1 - 0.05^(1/30)) = 47.4 < 47.6), above the power figure."""
    spec = cartpole_return_spec()
    x_p = np.array([500.0, 500.0, 500.0, 480.0, 500.0])
    base = np.array([500.0, 490.0, 500.0, 500.0, 500.0])
    r = judge(spec, x_p, base, 0.05)
    assert r.verdict is Verdict.INCONCLUSIVE
    power_n = smallest_n_by_search(lambda n: tost_design_power(
        spec.margin, x_p.std(ddof=1), base.std(ddof=1), n, 0.05, Harm.DECREASE))
    assert power_n < 30
    assert r.seeds_design.n == 30


def test_above_maximum_flag_by_hand() -> None:
    assert above_max(SeedsNeeded(25, ""), 20) is True
    assert above_max(SeedsNeeded(20, ""), 20) is False
    assert above_max(SeedsNeeded(None, "beyond the cap"), 20) is True
    assert above_max(7, 5) is True and above_max(5, 5) is False
    assert above_max(SeedsNeeded(25, ""), None) is None and above_max(None, 20) is None


def test_alpha_per_look_splits_alpha() -> None:
    a = ThresholdAnalysis({}, Margins(), 0.05, 4, Windows(), ())
    assert a.alpha_per_look == pytest.approx(0.0125)
    assert a.ci_level == pytest.approx(0.975)


# -- whole analyses whose numbers are worked out from the runs in the test ------------------------------

def _baseline_final(runs, windows: Windows) -> tuple[float, float]:
    """(baseline's final return, budget) by hand: per seed the mean evaluation at env_steps >= 0.8 x
    budget, then the mean over seeds."""
    budget = max(float(np.max(h.steps)) for r in runs.values() for h in r.histories.values())
    per_seed = []
    for k, r in runs.items():
        if k.p == 1.0:
            h = r.histories[EVAL_RETURN]
            per_seed.append(float(np.mean(h.values[h.steps >= (1 - windows.final_fraction) * budget])))
    return float(np.mean(per_seed)), budget


def test_learning_target_and_window_by_hand() -> None:
    """random -30: target = -30 + 0.9 x (final - (-30)); the window ends at the first evaluation where
    the baseline's seed-mean curve (all seeds share the evaluation steps) reaches it."""
    runs = synthetic_runs(3, ps=(1.0, 0.9), n_seeds=4)
    facts = {ENV: EnvFacts(random_return=-30.0, action_dims=1)}
    env = analyse(runs, facts).envs[ENV]
    final, _ = _baseline_final(runs, Windows())
    target = -30.0 + 0.9 * (final + 30.0)
    assert env.learning_target == pytest.approx(target)
    steps = runs[RunKey(ENV, 1.0, 0)].histories[EVAL_RETURN].steps
    curve = np.mean([runs[RunKey(ENV, 1.0, s)].histories[EVAL_RETURN].values for s in range(4)], axis=0)
    first = steps[np.nonzero(curve >= target)[0][0]]
    assert env.windows["learning"] == (0.0, first)
    assert first < 0.5 * steps[-1]  # the curve rises over the first 40% and stays flat after


def test_kl_floor_is_in_kl_units_and_no_kl_seed_is_dropped() -> None:
    """kl is judged as a ratio of arithmetic means: its SD floor is resolution x (1.5 - 1) x the
    baseline's mean tail level, and a seed whose tail kl averages below 0 still counts."""
    runs = synthetic_runs(4, ps=(1.0, 0.9), n_seeds=5)
    key = RunKey(ENV, 0.9, 2)
    h = runs[key].histories
    shifted = History(h[KL_AFTER].steps, h[KL_AFTER].values - 2.0)  # tail mean about -1.75
    runs[key] = SeedRun({**h, KL_AFTER: shifted})
    env = analyse(runs, FACTS).envs[ENV]
    budget = float(h[KL_AFTER].steps[-1])
    tail = lambda hist: hist.values[hist.steps >= 0.5 * budget]
    base_level = np.mean([tail(runs[RunKey(ENV, 1.0, s)].histories[KL_AFTER]).mean() for s in range(5)])
    c = next(c for c in env.verdicts[(0.9, KL)].criteria if c.name == "level_tail")
    assert c.sd_floor == pytest.approx(0.1 * 0.5 * base_level)
    assert c.n_p == 5 and c.n_baseline == 5


def test_a_constant_series_takes_the_noise_floor_as_its_variability() -> None:
    """Every entropy series at p = 0.9 constant: its variability is the floor resolution x the entropy
    margin = 0.1 x 0.05, so the variability estimate is log(0.005) - mean(log v_1), v_1 the baseline
    seeds' std(diff) / sqrt(2) over the tail, computed here."""
    runs = synthetic_runs(5, ps=(1.0, 0.9), n_seeds=5)
    for s in range(5):
        key = RunKey(ENV, 0.9, s)
        h = runs[key].histories
        runs[key] = SeedRun({**h, ENTROPY: History(h[ENTROPY].steps, np.full(h[ENTROPY].steps.size, 0.7))})
    env = analyse(runs, FACTS).envs[ENV]
    v_1 = []
    for s in range(5):
        hist = runs[RunKey(ENV, 1.0, s)].histories[ENTROPY]
        x = hist.values[hist.steps >= 0.5 * hist.steps[-1]]
        v_1.append(np.std(np.diff(x), ddof=1) / math.sqrt(2))
    c = next(c for c in env.verdicts[(0.9, ENTROPY)].criteria if c.name == "variability_tail")
    assert c.estimate == pytest.approx(math.log(0.005) - np.mean(np.log(v_1)), rel=1e-9)
    assert c.verdict is Verdict.EQUIVALENT  # steadier is never a failure


def test_an_inconclusive_stop_is_open_with_the_baseline() -> None:
    """An inconclusive stop is open together with the baseline p = 1 (more seeds go to both)."""
    from analysis.walk import open_p
    runs = synthetic_runs(6, ps=(1.0, 0.9), n_seeds=3, noise_sd=0.6, offset_sd=0.3)
    env = analyse(runs, FACTS).envs[ENV]
    assert env.stop_verdict is Verdict.INCONCLUSIVE
    assert open_p(env) == (1.0, 0.9)


# -- the mechanism ----------------------------------------------------------------------------------------

def test_pooled_mechanism_quantities_are_ratios_of_tail_means() -> None:
    """A seed's noise scale is mean(trace) / mean(signal) over the tail, not the mean of the logged
    per-update ratio (which an update with signal <= 0 distorts); +inf when the pooled signal is <= 0."""
    steps = np.arange(1.0, 11.0)
    trace = np.array([9.0] * 5 + [2.0, 4.0, 6.0, 8.0, 10.0])  # tail (steps >= 6): mean 6
    signal = np.array([1.0] * 5 + [1.0, 2.0, 0.5, -0.5, 2.0])  # tail mean 1.0
    logged = trace / np.where(signal > 0, signal, np.nan)
    run = SeedRun({GRAD_NOISE_TRACE: History(steps, trace), GRAD_NOISE_SIGNAL: History(steps, signal),
                   GRAD_NOISE_SCALE: History(steps, logged)})
    env = SimpleNamespace(windows={"tail": Span(6.0, 10.0)})
    assert seed_mechanism(run, GRAD_NOISE_SCALE, env) == pytest.approx(6.0)
    negative = SeedRun({GRAD_NOISE_TRACE: History(steps, trace), GRAD_NOISE_SIGNAL: History(steps, -signal),
                        GRAD_NOISE_SCALE: History(steps, logged)})
    assert seed_mechanism(negative, GRAD_NOISE_SCALE, env) == math.inf


def test_mechanism_ratios_to_the_rollout_by_hand() -> None:
    """B_simple / T = noise scale / T and T / design effect per seed, then a seed mean with its t
    interval (mean_ci by hand: t_{0.95, 2})."""
    steps = np.arange(1.0, 11.0)
    runs = {}
    scales, deffs = [400.0, 600.0, 800.0], [2.0, 4.0, 5.0]
    for s, (b, d) in enumerate(zip(scales, deffs)):
        runs[RunKey(ENV, 1.0, s)] = SeedRun({
            GRAD_NOISE_TRACE: History(steps, np.full(10, b)), GRAD_NOISE_SIGNAL: History(steps, np.ones(10)),
            GRAD_NOISE_TRACE_BLOCKS: History(steps, np.full(10, d * b)), EVAL_RETURN: History(steps, np.ones(10))})
    env = SimpleNamespace(windows={"tail": Span(6.0, 10.0), "final": Span(8.0, 10.0)}, kl_estimate=KL_AFTER,
                          facts=EnvFacts(0.0, 1))
    mech = mechanism(env, runs, {}, 200.0, 0.9)
    assert mech.at_baseline[GRAD_NOISE_SCALE].mean == pytest.approx(600.0)
    assert mech.at_baseline[B_OVER_T].mean == pytest.approx(3.0)  # (2 + 3 + 4) / 3
    t_over = [100.0, 50.0, 40.0]
    t2 = 2.919986  # t_{0.95, 2} from the table
    half = t2 * np.std(t_over, ddof=1) / math.sqrt(3)
    s = mech.at_baseline[T_OVER_DEFF]
    assert (s.mean, s.low, s.high) == pytest.approx((190 / 3, 190 / 3 - half, 190 / 3 + half), rel=1e-6)
    assert mech.at_baseline[GRAD_DESIGN_EFFECT].mean == pytest.approx(11 / 3)



def test_the_fast_t_functions_give_scipys_values_to_the_bit() -> None:
    """analysis.statistics' scalar t_ppf, t_sf and nct_sf skip scipy.stats' argument checks: on a seeded
    sweep (df from 0.5 to 10^4, both tails, non-central shifts of either sign) and at the edges that take
    the checked path (q at 0 or 1, infinite x or df, df <= 0, a NaN shift) they equal scipy.stats exactly."""
    import random

    from analysis.statistics import nct_sf, t_ppf, t_sf

    rng = random.Random(7)
    for _ in range(3000):
        df = 10 ** rng.uniform(-0.3, 4)
        x, nc, q = rng.uniform(-12, 12), rng.uniform(-15, 15), rng.uniform(1e-9, 1 - 1e-9)
        assert t_ppf(q, df) == float(stats.t.ppf(q, df)), (q, df)
        assert t_sf(x, df) == float(stats.t.sf(x, df)), (x, df)
        assert nct_sf(x, df, nc) == float(stats.nct.sf(x, df, nc)), (x, df, nc)
    same = lambda a, b: a == b or (math.isnan(a) and math.isnan(b))  # noqa: E731
    for q, df in ((0.0, 5.0), (1.0, 5.0), (0.5, math.inf), (0.9, -1.0), (0.9, 0.0)):
        assert same(t_ppf(q, df), float(stats.t.ppf(q, df))), (q, df)
    for x, df, nc in ((math.inf, 5.0, 1.0), (-math.inf, 5.0, 1.0), (1.0, math.inf, 0.5), (1.0, 0.0, 0.5),
                      (1.0, 5.0, math.nan)):
        assert same(t_sf(x, df), float(stats.t.sf(x, df))), (x, df)
        assert same(nct_sf(x, df, nc), float(stats.nct.sf(x, df, nc))), (x, df, nc)


def test_every_planted_bug_of_the_mutation_check_still_applies() -> None:
    """benchmarks/mutation.py plants each bug by replacing a text that must occur exactly once in its file;
    an analysis edit that moves such a text would make the check stop, so the suite says so first."""
    from benchmarks.mutation import MUTANTS, check

    check(MUTANTS)  # exits with the list of mutants that no longer apply
    assert len(MUTANTS) >= 70 and any(m.file == "analysis/dose.py" for m in MUTANTS)
