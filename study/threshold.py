"""Locate the threshold p* per environment: the lowest subsampling fraction that still agrees with p = 1.

Pure analysis (numpy and scipy; no MLflow, no plotting). Input: per run (env_id, p, seed) the history of
each of the six stability metrics as arrays of env_steps and values. Output: for every env, every p < 1
and every metric a verdict (agrees with p = 1 / does not / insufficient data) with its effect size and a
95% bootstrap CI across seeds, and p* with the metric that breaks first below it.

Why a test of *agreement*, not of difference: the paper's claim is "p = 0.75 still behaves like vanilla
PPO", so a p must show that it stays within a tolerance of p = 1 (an equivalence / non-inferiority check
of a confidence interval against a margin). A p that merely fails to be significantly different with 5
seeds would otherwise pass by lack of data. With few seeds a CI cannot be narrower than seed noise, so
every margin is also at least ``seed_tol`` across-seed SDs: pure seed noise passes, and with 5 seeds
per p a shift of about seed_tol + 1 SDs or more is detected. All formulas, and the simulations
behind the defaults, are in ``AgreementCriteria``'s docstring.
"""

from __future__ import annotations

import enum
import math
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import stats

from trainables.ppo.metrics import EVAL_RETURN, STABILITY_METRICS

PAPER_P_STAR = 0.75
"""The paper's reported threshold: the lowest p at which all six metrics still agree with vanilla PPO."""

BASELINE_P = 1.0


class ThresholdError(ValueError):
    """The input cannot be analysed (no baseline, a metric missing everywhere); the message says what."""


class ThresholdWarning(UserWarning):
    """The analysis went on, but some verdicts rest on less data than asked for."""


class Verdict(str, enum.Enum):
    """Outcome of one (env, p, metric) comparison with p = 1."""

    AGREES = "agrees"
    DISAGREES = "does not agree"
    INSUFFICIENT = "insufficient data"


class History(NamedTuple):
    """One metric of one run: values logged at env_steps (both shape (T,), any order)."""

    steps: np.ndarray
    values: np.ndarray


class RunKey(NamedTuple):
    """Identity of one threshold-stage run."""

    env_id: str
    p: float
    seed: int


@dataclass(frozen=True)
class AgreementCriteria:
    """When a p < 1 "agrees with p = 1" on a metric. Defaults are for 5 seeds per p.

    Windows are fractions of the environment's training budget ``T`` = the largest env_steps logged by
    any run of that environment (so a run stopped early contributes nothing to a late window rather
    than its early-training values). Per seed the analysis reduces each history to a number:

    - ``eval_return``: final performance ``F`` = interquartile mean (``scipy.stats.trim_mean(x, 0.25)``)
      of the values with env_steps >= (1 - return_window) * T.
    - other five metrics, on the values x_1..x_n with env_steps >= (1 - stability_window) * T:
      level ``L = mean(x)``; variability ``V = std(diff(x), ddof=1) / sqrt(2)`` (first differences take
      out a slow trend, so an entropy curve that drifts steadily is not mistaken for a noisy one; the
      sqrt(2) makes V the per-update noise SD for white noise).

    Then, with means over seeds, subscript 1 for the baseline (p = 1) and p for the fraction tested,
    ``sd(X)`` the across-seed SD of X pooled within all p groups of the environment (``seed_scale``:
    ``sqrt(sum_i (n_i - 1) var_i / sum_i (n_i - 1))``, ddof=1), and CI the two-sided ``confidence``
    percentile bootstrap CI of D (``scipy.stats.bootstrap`` over two independent samples of seeds,
    ``paired=False``):

    - eval_return (one-sided; better returns never disagree):
      ``D = mean(F_p) - mean(F_1)``, margin ``M = max(return_tol * |mean(F_1)|, seed_tol * sd(F), eps)``;
      agrees iff ``CI_low(D) >= -M``.
    - level (two-sided; a drift either way disagrees):
      ``D = mean(L_p) - mean(L_1)``, ``M = max(seed_tol * sd(L), eps * max(1, |mean(L_1)|))``;
      agrees iff ``-M <= CI_low(D)`` and ``CI_high(D) <= M``.
    - variability (one-sided; a steadier metric never disagrees):
      ``D = log(mean(V_p) / mean(V_1))``, ``M = max(log(1 + variability_tol), seed_tol * sd(log V))``;
      agrees iff ``CI_high(D) <= M``.
    - a stability metric agrees iff both its level and its variability agree; any criterion with fewer
      than ``min_seeds`` usable seeds on either side makes the metric "insufficient data".

    The effect size reported is ``D / M``: |effect| = 1 is the edge of the tolerance, so effects can be
    compared across metrics.

    Why ``seed_tol = 4``: a CI from 5 seeds per side is about +-1.1 seed SDs wide, and a grid of
    6 p values x 11 criteria fails as a whole if any one criterion fails by chance. Simulated with 7
    groups of 5 normal seeds: a single level criterion passes pure seed noise in 99.0% of draws at
    seed_tol = 3 and in all 1000 draws at 4; at 4 a clean shift of 4 seed SDs fails in 92.5%, of 5 SDs
    in 99.3%. A whole null study (7 p values, per-seed offsets, white noise whose SD varies 10% across
    seeds, 50 updates per window) found the true p* (the smallest p) in 74% of 150 draws at 3 and
    in all 150 at 4. ``return_tol`` and ``variability_tol`` are material tolerances that take over
    when seeds agree closely (for example CartPole's saturated return of 500).
    """

    return_window: float = 0.2
    """Fraction of training at the end over which final eval_return is measured (IQM)."""
    stability_window: float = 0.5
    """Fraction of training at the end over which level and variability are measured."""
    return_tol: float = 0.1
    """Largest tolerated drop of final eval_return, as a fraction of |baseline mean| (10%)."""
    variability_tol: float = 0.25
    """Largest tolerated increase of a metric's update-to-update noise SD (25%)."""
    seed_tol: float = 4.0
    """Every margin is at least this many across-seed SDs (``seed_scale``): what 5 seeds cannot resolve."""
    confidence: float = 0.95
    """Confidence level of the two-sided bootstrap CIs."""
    n_resamples: int = 2000
    """Bootstrap resamples per CI."""
    random_state: int = 0
    """Seed of every bootstrap (a fresh generator per CI, so results do not depend on order)."""
    min_seeds: int = 2
    """Fewest seeds per side for a CI; fewer gives "insufficient data"."""
    eps: float = 1e-9
    """Floor of a margin, so identical constant histories agree instead of dividing by zero."""

    def __post_init__(self) -> None:
        for name in ("return_window", "stability_window", "confidence"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ValueError(f"AgreementCriteria.{name} must be in (0, 1], got {value}")
        for name in ("return_tol", "variability_tol", "seed_tol", "eps"):
            if getattr(self, name) < 0:
                raise ValueError(f"AgreementCriteria.{name} must be >= 0, got {getattr(self, name)}")
        if self.min_seeds < 2:
            raise ValueError(f"AgreementCriteria.min_seeds must be >= 2 (a CI needs 2 seeds), "
                             f"got {self.min_seeds}")
        if self.n_resamples < 100:
            raise ValueError(f"AgreementCriteria.n_resamples must be >= 100, got {self.n_resamples}")


@dataclass(frozen=True)
class Comparison:
    """One criterion of one metric at one p: difference D to the baseline, its CI, margin M, verdict."""

    criterion: str
    """``final_iqm``, ``level`` or ``variability``."""
    delta: float
    ci_low: float
    ci_high: float
    margin: float
    verdict: Verdict
    n_p: int
    """Seeds used on the p side."""
    n_baseline: int
    """Seeds used on the baseline side."""

    @property
    def effect(self) -> float:
        """D / M: +-1 is the edge of the tolerance."""
        return self.delta / self.margin if self.margin > 0 else math.nan


@dataclass(frozen=True)
class MetricVerdict:
    """Verdict of one metric at one p, from its criteria (one for eval_return, two for the others)."""

    metric: str
    p: float
    verdict: Verdict
    comparisons: tuple[Comparison, ...]

    @property
    def effect(self) -> float:
        """Headline effect: the criterion closest to (or furthest past) its tolerance edge."""
        effects = [c.effect for c in self.comparisons if math.isfinite(c.effect)]
        return max(effects, key=abs) if effects else math.nan


@dataclass(frozen=True)
class EnvThreshold:
    """Result for one environment."""

    env_id: str
    p_values: tuple[float, ...]
    """Tested fractions below 1, descending."""
    verdicts: Mapping[tuple[float, str], MetricVerdict]
    """(p, metric) -> verdict."""
    p_star: float
    """Smallest p such that it and every larger tested p agree on all six metrics; 1.0 if none does."""
    breaking_p: float | None
    """Largest tested p that does not agree on every metric (the first below p*); None if all agree."""
    first_breaking: tuple[str, ...]
    """Metrics that fail ("does not agree") at breaking_p."""
    limited_by_data: bool
    """True if the walk down from p = 1 stopped at a p with "insufficient data" rather than a failure."""
    n_seeds: Mapping[float, int]
    """Seeds per p, baseline included."""
    paper_p_star: float = PAPER_P_STAR


@dataclass(frozen=True)
class ThresholdAnalysis:
    """Results of all environments, the criteria used and the warnings raised on the way."""

    envs: Mapping[str, EnvThreshold]
    criteria: AgreementCriteria
    warnings: tuple[str, ...]


# -- per-seed reductions -------------------------------------------------------------------------------

def iqm(values: np.ndarray) -> float:
    """Interquartile mean: mean of the middle 50% (robust to a few outlier evaluations)."""
    return float(stats.trim_mean(values, 0.25))


def level(values: np.ndarray) -> float:
    """Mean of the window."""
    return float(np.mean(values))


def variability(values: np.ndarray) -> float:
    """Update-to-update noise SD: std(diff(x), ddof=1) / sqrt(2); NaN for fewer than 3 values."""
    if values.size < 3:
        return math.nan
    return float(np.std(np.diff(values), ddof=1) / math.sqrt(2.0))


def _window(history: History, start: float) -> np.ndarray:
    """Finite values logged at env_steps >= start, in env_steps order."""
    order = np.argsort(history.steps, kind="stable")
    steps = np.asarray(history.steps, dtype=float)[order]
    values = np.asarray(history.values, dtype=float)[order]
    keep = (steps >= start) & np.isfinite(values)
    return values[keep]


# -- comparisons ---------------------------------------------------------------------------------------

def _mean_diff(a: np.ndarray, b: np.ndarray, axis: int) -> np.ndarray:
    return np.mean(a, axis=axis) - np.mean(b, axis=axis)


def _log_mean_ratio(a: np.ndarray, b: np.ndarray, axis: int) -> np.ndarray:
    return np.log(np.mean(a, axis=axis)) - np.log(np.mean(b, axis=axis))


def bootstrap_ci(
    sample_p: np.ndarray,
    sample_1: np.ndarray,
    statistic: Callable[[np.ndarray, np.ndarray, int], np.ndarray],
    criteria: AgreementCriteria,
) -> tuple[float, float]:
    """Two-sample percentile bootstrap CI of statistic(p side, baseline side), seeds resampled per side.

    Percentile rather than BCa: BCa is undefined for degenerate samples (all seeds equal), which
    synthetic and saturated runs (CartPole at 500) produce.
    """
    result = stats.bootstrap(
        (sample_p, sample_1), statistic, vectorized=True, paired=False,
        n_resamples=criteria.n_resamples, confidence_level=criteria.confidence,
        method="percentile", rng=np.random.default_rng(criteria.random_state),
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def seed_scale(groups: list[np.ndarray]) -> float:
    """Across-seed SD of a per-seed statistic, pooled within the env's p groups (ANOVA's within SD).

    ``sqrt(sum_i (n_i - 1) var_i / sum_i (n_i - 1))`` over groups with n_i >= 2 seeds (ddof=1 each);
    NaN if there is none. Why not the baseline's SD alone: from 5 seeds an SD has 4 degrees of
    freedom and is often half its true value by chance, which made pure seed noise fail (see
    AgreementCriteria); 7 groups of 5 give 28. Within-group variances do not grow with shifts between
    p, so a drifting p does not widen its own margin.
    """
    usable = [g for g in groups if g.size >= 2]
    if not usable:
        return math.nan
    dof = sum(g.size - 1 for g in usable)
    return math.sqrt(sum((g.size - 1) * float(np.var(g, ddof=1)) for g in usable) / dof)


def _insufficient(criterion: str, n_p: int, n_1: int) -> Comparison:
    return Comparison(criterion, math.nan, math.nan, math.nan, math.nan, Verdict.INSUFFICIENT, n_p, n_1)


def compare_final_return(
    f_p: np.ndarray, f_1: np.ndarray, seed_sd: float, criteria: AgreementCriteria
) -> Comparison:
    """eval_return criterion on per-seed final IQMs (shape (n_p,), (n_1,)); see AgreementCriteria."""
    if min(f_p.size, f_1.size) < criteria.min_seeds:
        return _insufficient("final_iqm", f_p.size, f_1.size)
    delta = float(np.mean(f_p) - np.mean(f_1))
    low, high = bootstrap_ci(f_p, f_1, _mean_diff, criteria)
    margin = max(criteria.return_tol * abs(float(np.mean(f_1))), criteria.seed_tol * seed_sd, criteria.eps)
    verdict = Verdict.AGREES if low >= -margin else Verdict.DISAGREES
    return Comparison("final_iqm", delta, low, high, margin, verdict, f_p.size, f_1.size)


def compare_level(
    l_p: np.ndarray, l_1: np.ndarray, seed_sd: float, criteria: AgreementCriteria
) -> Comparison:
    """Two-sided level criterion on per-seed window means; see AgreementCriteria."""
    if min(l_p.size, l_1.size) < criteria.min_seeds:
        return _insufficient("level", l_p.size, l_1.size)
    delta = float(np.mean(l_p) - np.mean(l_1))
    low, high = bootstrap_ci(l_p, l_1, _mean_diff, criteria)
    margin = max(criteria.seed_tol * seed_sd, criteria.eps * max(1.0, abs(float(np.mean(l_1)))))
    verdict = Verdict.AGREES if -margin <= low and high <= margin else Verdict.DISAGREES
    return Comparison("level", delta, low, high, margin, verdict, l_p.size, l_1.size)


def compare_variability(
    v_p: np.ndarray, v_1: np.ndarray, seed_sd_log: float, criteria: AgreementCriteria
) -> Comparison:
    """One-sided variability criterion on per-seed noise SDs; seed_sd_log is the seed scale of log V."""
    if min(v_p.size, v_1.size) < criteria.min_seeds:
        return _insufficient("variability", v_p.size, v_1.size)
    # A constant history has V = 0; the floor keeps log finite so that two constant groups agree.
    v_p, v_1 = np.maximum(v_p, criteria.eps), np.maximum(v_1, criteria.eps)
    delta = float(np.log(np.mean(v_p)) - np.log(np.mean(v_1)))
    low, high = bootstrap_ci(v_p, v_1, _log_mean_ratio, criteria)
    margin = max(math.log1p(criteria.variability_tol), criteria.seed_tol * seed_sd_log)
    verdict = Verdict.AGREES if high <= margin else Verdict.DISAGREES
    return Comparison("variability", delta, low, high, margin, verdict, v_p.size, v_1.size)


def _combine(verdicts: list[Verdict]) -> Verdict:
    """A metric agrees only if every criterion does; a failure outranks missing data."""
    if Verdict.DISAGREES in verdicts:
        return Verdict.DISAGREES
    if Verdict.INSUFFICIENT in verdicts:
        return Verdict.INSUFFICIENT
    return Verdict.AGREES


# -- the analysis --------------------------------------------------------------------------------------

def _summaries(
    runs: Mapping[RunKey, Mapping[str, History]],
    budget: float,
    criteria: AgreementCriteria,
    notes: list[str],
) -> dict[tuple[float, str, str], dict[int, float]]:
    """(p, metric, criterion) -> {seed: per-seed number}; runs without data in a window are left out."""
    out: dict[tuple[float, str, str], dict[int, float]] = {}
    for key, metrics in sorted(runs.items()):
        missing, empty = [], []
        for metric in STABILITY_METRICS:
            history = metrics.get(metric)
            if history is None:
                missing.append(metric)
                continue
            if metric == EVAL_RETURN:
                window = _window(history, (1.0 - criteria.return_window) * budget)
                reductions = {"final_iqm": iqm(window) if window.size else math.nan}
            else:
                window = _window(history, (1.0 - criteria.stability_window) * budget)
                reductions = {"level": level(window) if window.size else math.nan,
                              "variability": variability(window)}
            if not window.size:
                empty.append(metric)
            for criterion, value in reductions.items():
                if math.isfinite(value):
                    out.setdefault((key.p, metric, criterion), {})[key.seed] = value
        where = f"env {key.env_id!r} p={key.p:g} seed={key.seed}"
        if missing:
            notes.append(f"{where}: metric(s) {', '.join(map(repr, missing))} missing; "
                         "that seed is left out of their comparisons")
        if empty:
            last = max(float(np.max(h.steps, initial=0)) for h in metrics.values())
            notes.append(f"{where}: no {', '.join(map(repr, empty))} values in the final window (run ends at "
                         f"{last:g} of {budget:g} env_steps); that seed is left out of their comparisons")
    return out


def analyse_env(
    env_id: str, runs: Mapping[RunKey, Mapping[str, History]], criteria: AgreementCriteria, notes: list[str]
) -> EnvThreshold:
    """Verdicts and p* for one environment; ``runs`` holds only that environment's runs."""
    p_found = sorted({k.p for k in runs}, reverse=True)
    if BASELINE_P not in p_found:
        raise ThresholdError(f"env {env_id!r}: no baseline runs with p = 1; found p = "
                             + ", ".join(f"{p:g}" for p in p_found))
    for metric in STABILITY_METRICS:
        if not any(metric in m for m in runs.values()):
            found = sorted({name for m in runs.values() for name in m})
            raise ThresholdError(f"env {env_id!r}: metric {metric!r} is missing from every run "
                                 f"(metrics found: {', '.join(found) or 'none'})")
    n_seeds = {p: len({k.seed for k in runs if k.p == p}) for p in p_found}
    if min(n_seeds.values()) < criteria.min_seeds:
        few = ", ".join(f"p={p:g}: {n}" for p, n in n_seeds.items() if n < criteria.min_seeds)
        notes.append(f"env {env_id!r}: CIs need >= {criteria.min_seeds} seeds per p ({few} seed(s)); "
                     "those verdicts are 'insufficient data'")
    budget = max(float(np.max(h.steps, initial=0)) for m in runs.values() for h in m.values())
    summaries = _summaries(runs, budget, criteria, notes)

    def sample(p: float, metric: str, criterion: str) -> np.ndarray:
        return np.array(list(summaries.get((p, metric, criterion), {}).values()), dtype=float)

    def log_v(v: np.ndarray) -> np.ndarray:
        return np.log(np.maximum(v, criteria.eps))

    # One seed scale per (metric, criterion), from every p group of the env (see seed_scale).
    sd_return = seed_scale([sample(p, EVAL_RETURN, "final_iqm") for p in p_found])
    sd_level = {m: seed_scale([sample(p, m, "level") for p in p_found]) for m in STABILITY_METRICS}
    sd_log_v = {m: seed_scale([log_v(sample(p, m, "variability")) for p in p_found])
                for m in STABILITY_METRICS}

    def judge(p: float, metric: str) -> tuple[Comparison, ...]:
        def pair(criterion: str) -> tuple[np.ndarray, np.ndarray]:
            return sample(p, metric, criterion), sample(BASELINE_P, metric, criterion)

        if metric == EVAL_RETURN:
            return (compare_final_return(*pair("final_iqm"), sd_return, criteria),)
        return (compare_level(*pair("level"), sd_level[metric], criteria),
                compare_variability(*pair("variability"), sd_log_v[metric], criteria))

    p_values = tuple(p for p in p_found if p < BASELINE_P)
    verdicts: dict[tuple[float, str], MetricVerdict] = {}
    for p in p_values:
        for metric in STABILITY_METRICS:
            comps = judge(p, metric)
            verdicts[(p, metric)] = MetricVerdict(metric, p, _combine([c.verdict for c in comps]), comps)

    # Walk down from p = 1: p* is the last p before the first one that does not agree on all metrics.
    p_star, breaking_p, first_breaking, limited = BASELINE_P, None, (), False
    for p in p_values:
        row = [verdicts[(p, m)].verdict for m in STABILITY_METRICS]
        if all(v is Verdict.AGREES for v in row):
            p_star = p
            continue
        breaking_p = p
        first_breaking = tuple(m for m in STABILITY_METRICS if verdicts[(p, m)].verdict is Verdict.DISAGREES)
        limited = not first_breaking
        break
    return EnvThreshold(env_id, p_values, verdicts, p_star, breaking_p, first_breaking, limited, n_seeds)


def analyse(
    runs: Mapping[RunKey, Mapping[str, History]], criteria: AgreementCriteria | None = None
) -> ThresholdAnalysis:
    """Analyse every environment in ``runs`` ((env_id, p, seed) -> metric name -> History).

    Raises ThresholdError for input that cannot be analysed; issues a ThresholdWarning (also kept in
    the result's ``warnings``) where verdicts rest on less data than asked for.
    """
    criteria = criteria or AgreementCriteria()
    if not runs:
        raise ThresholdError("no runs to analyse")
    notes: list[str] = []
    envs: dict[str, EnvThreshold] = {}
    for env_id in sorted({k.env_id for k in runs}):
        env_runs = {k: v for k, v in runs.items() if k.env_id == env_id}
        envs[env_id] = analyse_env(env_id, env_runs, criteria, notes)
    for note in notes:
        warnings.warn(note, ThresholdWarning, stacklevel=2)
    return ThresholdAnalysis(envs, criteria, tuple(notes))
