"""The statistics of one criterion: intervals, the three-way decision, p-values, power and seeds needed.

Pure numpy/scipy on per-seed values (one number per seed and side); no knowledge of metrics, windows or
runs. docs/analysis.md explains each choice; in short:

- :func:`difference_interval`: the t interval of mean(x_p) - mean(x_1) with each side's SD floored at a
  declared resolution (zero spread is never certainty; the smaller side's seeds all tied take the other
  side's SD, :func:`side_sds`) and the degrees of freedom of Welch-Satterthwaite
  when both sides have the same number of seeds, min(n_p, n_1) - 1 (Hsu) when they differ (Welch's
  one-sided level drifts above alpha for unequal counts of skewed seeds; Hsu's does not).
- :func:`ratio_interval`: Fieller's interval for the ratio of two arithmetic means (a quantity such as
  the KL estimate whose per-seed means can be 0 or below), returned on the log scale.
- :func:`ceiling_excess`: the exact (Clopper-Pearson) upper bound on the rate of seeds below a return
  bound minus the observed rate: what seeds that were never seen to collapse may still hide.
- :func:`holm`: Holm's step-down rejections for a family of p-values.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy import special, stats

from analysis.model import MIN_SEEDS, POWER, SEEDS_CAP, Harm, SeedsNeeded, Verdict

try:  # the ufunc behind scipy.stats.nct.sf (private name; the public path below when it moves)
    from scipy.special._ufuncs import _nct_sf
except ImportError:  # pragma: no cover - another scipy
    _nct_sf = None


# -- scalar t quantiles and tails ---------------------------------------------------------------------
# scipy.stats' distribution methods check and broadcast their arguments on every call (about 100 us); the
# power search and the walk call them tens of thousands of times per analysis, where that was a quarter
# of a committed study's record build. On the domain below these call the ufuncs the methods end in, so
# every value is the same to the bit (tests/test_analysis_units.py); elsewhere they are the methods.

def t_ppf(q: float, df: float) -> float:
    """``scipy.stats.t.ppf(q, df)`` for a scalar."""
    if 0.0 < q < 1.0 and 0.0 < df < math.inf:
        return float(special.stdtrit(df, q))
    return float(stats.t.ppf(q, df))


def t_sf(x: float, df: float) -> float:
    """``scipy.stats.t.sf(x, df)`` for a scalar."""
    if math.isfinite(x) and 0.0 < df < math.inf:
        return float(special.stdtr(df, -x))
    return float(stats.t.sf(x, df))


def nct_sf(x: float, df: float, nc: float) -> float:
    """``scipy.stats.nct.sf(x, df, nc)`` for a scalar."""
    if _nct_sf is not None and math.isfinite(x) and 0.0 < df < math.inf and math.isfinite(nc):
        value = float(_nct_sf(x, df, nc))
        return 0.0 if value < 0.0 else 1.0 if value > 1.0 else value
    return float(stats.nct.sf(x, df, nc))


class Interval(NamedTuple):
    """A two-sided interval of p minus baseline, with what it was built from."""

    estimate: float
    low: float
    high: float
    se: float
    """Standard error of the estimate (with the SD floors)."""
    df: float
    """Degrees of freedom of its t quantile (inf when both sides are exact)."""


def degrees_of_freedom(var_p: float, var_1: float, n_p: int, n_1: int) -> float:
    """Welch-Satterthwaite df for equal seed counts, Hsu's min(n_p, n_1) - 1 for unequal ones.

    ``var_p``, ``var_1``: each side's squared standard error (SD^2 / n). Both 0 gives inf.
    """
    if var_p + var_1 <= 0.0:
        return math.inf
    if n_p != n_1:
        return float(min(n_p, n_1) - 1)
    return (var_p + var_1) ** 2 / (var_p * var_p / (n_p - 1) + var_1 * var_1 / (n_1 - 1))


def floored_sd(x: np.ndarray, floor: float) -> float:
    """SD (ddof=1) of x, at least ``floor`` (0 for fewer than 2 values before the floor)."""
    sd = float(np.std(x, ddof=1)) if x.size >= 2 else 0.0
    return max(sd, floor)


def side_sds(x_p: np.ndarray, x_1: np.ndarray, floor: float) -> tuple[float, float]:
    """(SD at p, SD at the baseline) for an interval: each :func:`floored_sd`, except that a side whose
    seeds are all tied (two or more, one value) and fewer than the other side's, which are not tied,
    takes the other side's SD when that is larger.

    A few seeds on one value are a point mass (a noise floor, a cap) met by chance, not evidence of no
    spread: on CartPole-v1's value_bias variability_tail, 9 of 20 p = 1 seeds sit at the noise floor, a
    5-seed arm lands all on it in 2% of studies and its floored SD then let 1.9 x alpha' of false
    "equivalent" through at the margin's edge, 5 vs 20 (docs/analysis.md, "Real seeds at the margin's
    edge"). The larger side's ties are left alone: many seeds on one value are evidence of the point
    mass itself (CartPole's baseline at the return cap), and equal counts keep Welch's own rule.
    """
    s_p, s_1 = floored_sd(x_p, floor), floored_sd(x_1, floor)
    tied_p, tied_1 = (x.size >= 2 and bool(np.all(x == x[0])) for x in (x_p, x_1))
    if tied_p and not tied_1 and x_p.size < x_1.size:
        s_p = max(s_p, s_1)
    elif tied_1 and not tied_p and x_1.size < x_p.size:
        s_1 = max(s_1, s_p)
    return s_p, s_1


def difference_interval(x_p: np.ndarray, x_1: np.ndarray, level: float, sd_floor: float = 0.0) -> Interval:
    """Two-sided ``level`` t interval of mean(x_p) - mean(x_1); shapes (n_p,), (n_1,), n >= 2.

    Each side's SD is max(SD, sd_floor), a smaller side of tied seeds the other side's (:func:`side_sds`); df by
    :func:`degrees_of_freedom`. With sd_floor = 0 and both SDs 0 the interval is the point [d, d] (only
    for data declared exact).
    """
    x_p, x_1 = np.asarray(x_p, dtype=float), np.asarray(x_1, dtype=float)
    s_p, s_1 = side_sds(x_p, x_1, sd_floor)
    a, b = s_p ** 2 / x_p.size, s_1 ** 2 / x_1.size
    d = float(np.mean(x_p) - np.mean(x_1))
    se = math.sqrt(a + b)
    df = degrees_of_freedom(a, b, x_p.size, x_1.size)
    if se == 0.0:
        return Interval(d, d, d, 0.0, math.inf)
    half = t_ppf(0.5 + level / 2.0, df) * se
    return Interval(d, d - half, d + half, se, df)


def ratio_interval(x_p: np.ndarray, x_1: np.ndarray, level: float, sd_floor: float = 0.0) -> Interval:
    """Fieller's two-sided ``level`` interval of mean(x_p) / mean(x_1), returned as log(ratio).

    Every seed counts, at or below 0 included (a per-seed KL estimate can average below 0). The set of
    R with (m_p - R m_1)^2 <= t^2 (v_p + R^2 v_1) (v: squared standard errors with the SD floor, t the
    quantile at the df of :func:`degrees_of_freedom`, SDs by :func:`side_sds`) is an interval when the
    baseline's mean is shown positive (m_1^2 > t^2 v_1), otherwise unbounded: (-inf, inf). Bounds at or
    below 0 become -inf on the log scale. ``se`` is the delta-method SE of log(ratio) (NaN when a mean is <= 0).
    """
    x_p, x_1 = np.asarray(x_p, dtype=float), np.asarray(x_1, dtype=float)
    m_p, m_1 = float(np.mean(x_p)), float(np.mean(x_1))
    s_p, s_1 = side_sds(x_p, x_1, sd_floor)
    v_p, v_1 = s_p ** 2 / x_p.size, s_1 ** 2 / x_1.size
    df = degrees_of_freedom(v_p, v_1, x_p.size, x_1.size)
    estimate = math.log(m_p / m_1) if m_p > 0 and m_1 > 0 else math.nan
    se = math.sqrt(v_p / m_p ** 2 + v_1 / m_1 ** 2) if m_p > 0 and m_1 > 0 else math.nan
    t = t_ppf(0.5 + level / 2.0, df) if math.isfinite(df) else 0.0
    a = m_1 * m_1 - t * t * v_1
    if m_1 <= 0 or a <= 0:
        return Interval(estimate, -math.inf, math.inf, se, df)
    root = math.sqrt(t * t * (v_p * a + v_1 * m_p * m_p))
    low, high = (m_p * m_1 - root) / a, (m_p * m_1 + root) / a

    def log_or_minus_inf(r: float) -> float:
        return math.log(r) if r > 0 else -math.inf

    return Interval(estimate, log_or_minus_inf(low), log_or_minus_inf(high), se, df)


def clopper_pearson_upper(k: int, n: int, alpha: float) -> float:
    """Exact one-sided (1 - alpha) upper bound of a binomial rate with k events in n trials."""
    if k >= n:
        return 1.0
    return float(stats.beta.ppf(1.0 - alpha, k + 1, n - k))


def ceiling_excess(k_below: int, n: int, alpha: float) -> float:
    """Upper bound of the rate of seeds below a bound beyond the rate seen: CP upper(k, n) - k / n.

    With every seed at the bound (k = 0) it is 1 - alpha^(1/n): five seeds at CartPole's cap cannot
    exclude that 45% of seeds collapse (alpha 0.05), twenty not that 14% do.
    """
    return clopper_pearson_upper(k_below, n, alpha) - k_below / n


def decide(low: float, high: float, margin: float, harm: Harm) -> Verdict:
    """Three-way verdict of an interval [low, high] of p minus baseline against margin M > 0.

    both: equivalent iff -M < low and high < M; different iff low > M or high < -M.
    decrease: equivalent iff low > -M; different iff high < -M.
    increase: equivalent iff high < M; different iff low > M.
    Anything else is inconclusive.
    """
    if harm is Harm.DECREASE:
        return (Verdict.EQUIVALENT if low > -margin else
                Verdict.DIFFERENT if high < -margin else Verdict.INCONCLUSIVE)
    if harm is Harm.INCREASE:
        return (Verdict.EQUIVALENT if high < margin else
                Verdict.DIFFERENT if low > margin else Verdict.INCONCLUSIVE)
    if -margin < low and high < margin:
        return Verdict.EQUIVALENT
    if low > margin or high < -margin:
        return Verdict.DIFFERENT
    return Verdict.INCONCLUSIVE


def p_value_different(estimate: float, se: float, df: float, margin: float, harm: Harm) -> float:
    """One-sided p-value of "the difference lies beyond the margin on the harmful side".

    decrease: H0 D >= -M; increase: H0 D <= M; both: the smaller of the two sides' p-values (each side
    is a one-sided test at the level of the interval's tail, as :func:`decide` uses them). NaN without
    an estimate; 0 or 1 for an exact (se = 0) estimate.
    """
    if not (math.isfinite(estimate) and math.isfinite(margin)) or not se >= 0:
        return math.nan

    def beyond(t_stat: float) -> float:  # P(T >= t_stat)
        if se == 0.0:
            return 0.0 if t_stat > 0 else 1.0
        return t_sf(t_stat / se, df)

    if harm is Harm.DECREASE:
        return beyond(-margin - estimate)
    if harm is Harm.INCREASE:
        return beyond(estimate - margin)
    return min(beyond(-margin - estimate), beyond(estimate - margin))


def holm(p_values: Sequence[float], alpha: float) -> list[bool]:
    """Holm's step-down rejections at family-wise level alpha (NaN p-values are never rejected and do
    not count in the family)."""
    order = sorted((p, i) for i, p in enumerate(p_values) if math.isfinite(p))
    m = len(order)
    rejected = [False] * len(p_values)
    for rank, (p, i) in enumerate(order):
        if p > alpha / (m - rank):
            break
        rejected[i] = True
    return rejected


# -- power and seeds needed ------------------------------------------------------------------------------

def _one_sided_power(shift: float, se: float, df: float, t_crit: float) -> float:
    """P(estimate / se crosses t_crit) for a t test whose true standardized shift is shift / se."""
    return nct_sf(t_crit, df, shift / se)


def criterion_power(
    delta: float, margin: float, sd_p: float, sd_1: float, n: int, harm: Harm, alpha: float
) -> float:
    """Power with n seeds per side to settle the criterion, if the true difference is ``delta``.

    Inside the equivalence region (|delta| < M for ``both``, delta > -M for ``decrease``, delta < M
    for ``increase``) it is the power to show equivalence, otherwise the power to show a difference.
    One-sided tests at alpha on the t statistic with n per side (equal counts: Welch df):
    SE = sqrt((sd_p^2 + sd_1^2) / n), df = (sd_p^2 + sd_1^2)^2 (n - 1) / (sd_p^4 + sd_1^4),
    power = P(noncentral t(df, shift / SE) > t_{1-alpha, df}). Two-sided equivalence (TOST) needs both
    one-sided tests: power = max(0, P_lower + P_upper - 1), the standard Bonferroni-type bound.
    """
    var = sd_p * sd_p + sd_1 * sd_1
    if var <= 0.0:
        return math.nan
    se = math.sqrt(var / n)
    df = var * var * (n - 1) / (sd_p ** 4 + sd_1 ** 4)
    t_crit = t_ppf(1.0 - alpha, df)
    if harm is Harm.DECREASE:
        return _one_sided_power(delta + margin if delta > -margin else -margin - delta, se, df, t_crit)
    if harm is Harm.INCREASE:
        return _one_sided_power(margin - delta if delta < margin else delta - margin, se, df, t_crit)
    if abs(delta) < margin:
        p_low = _one_sided_power(delta + margin, se, df, t_crit)
        p_high = _one_sided_power(margin - delta, se, df, t_crit)
        return max(0.0, p_low + p_high - 1.0)
    return _one_sided_power(abs(delta) - margin, se, df, t_crit)


def seeds_needed(
    delta: float, margin: float, sd_p: float, sd_1: float, harm: Harm, alpha: float,
    power: float = POWER, cap: int = SEEDS_CAP,
) -> SeedsNeeded:
    """Smallest n per side (MIN_SEEDS..cap) whose :func:`criterion_power` reaches ``power``.

    Assumes ``delta`` is the true difference and the SDs are the true SDs: with the observed estimate
    this is the plug-in figure, with delta = 0 the design figure. A delta on the margin's edge can never
    be settled; beyond the cap the answer is None with the reason.
    """
    if not (math.isfinite(delta) and math.isfinite(margin) and margin > 0):
        return SeedsNeeded(None, "no estimate or no margin")
    if sd_p * sd_p + sd_1 * sd_1 <= 0.0:
        return SeedsNeeded(None, "both SDs are 0: more seeds of the same values cannot move the interval")
    edge = {Harm.DECREASE: abs(delta + margin), Harm.INCREASE: abs(delta - margin),
            Harm.BOTH: abs(abs(delta) - margin)}[harm]
    goal = "different" if decide(delta, delta, margin, harm) is Verdict.DIFFERENT else "equivalent"
    if edge <= 1e-12 * max(1.0, margin):
        return SeedsNeeded(None, "the estimate lies on the margin's edge: no number of seeds settles it")

    def enough(n: int) -> bool:
        return criterion_power(delta, margin, sd_p, sd_1, n, harm, alpha) >= power

    if enough(cap):
        # Power grows with n (both one-sided powers do), so bisect for the smallest n that is enough.
        low, high = MIN_SEEDS - 1, cap  # enough(high) holds; low is below the range
        while high - low > 1:
            mid = (low + high) // 2
            low, high = (low, mid) if enough(mid) else (mid, high)
        return SeedsNeeded(high, f"{power:.0%} power to show {goal} if the true difference is "
                                 f"{delta:.4g} (SDs {sd_p:.3g}, {sd_1:.3g})")
    return SeedsNeeded(None, f"more than {cap} seeds per side for {power:.0%} power to show {goal} if the "
                             f"true difference is {delta:.4g}")


def ceiling_seeds(margin: float, width: float, alpha: float, cap: int = SEEDS_CAP) -> int | None:
    """Fewest seeds at p, none of them below the bound, whose ceiling excess times the return range
    ``width`` stays inside the margin: the smallest n with width x (1 - alpha^(1/n)) < margin (None
    beyond the cap)."""
    if not (margin > 0 and width > 0):
        return None
    if margin >= width:
        return MIN_SEEDS
    n = max(MIN_SEEDS, math.floor(math.log(alpha) / math.log1p(-margin / width)) + 1)
    return n if n <= cap else None


def mean_ci(values: Sequence[float], level: float) -> tuple[float, float, float]:
    """(mean, low, high): one-sample t interval at ``level`` over seeds (non-finite values dropped); NaN
    bounds below 2 values."""
    x = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(np.mean(x))
    if x.size < 2:
        return mean, math.nan, math.nan
    half = t_ppf(0.5 + level / 2, x.size - 1) * float(np.std(x, ddof=1)) / math.sqrt(x.size)
    return mean, mean - half, mean + half
