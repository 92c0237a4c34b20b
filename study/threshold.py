"""Locate the threshold p* per environment: the lowest subsampling fraction shown equivalent to p = 1.

Pure analysis (numpy and scipy; no MLflow, no plotting). Input: per run (env_id, p, seed) a
:class:`SeedRun`: the history of each logged metric (env_steps, values) and the run's status
(``completed`` or ``diverged``). Output: for every env, every p < 1 and every stability metric a
three-way verdict against declared margins (:mod:`study.margins`), p* from a fixed-sequence walk down
from p = 1, and the seeds that would settle each open question. The method, for a contributor, is in
docs/analysis.md; in short:

- Per seed, every criterion reduces a run to one number: the final return (mean of the evaluations in
  the last 20% of training), or a metric's level (window mean; log of it for kl and critic_loss) or
  variability (log of the update-to-update noise SD) on two windows, the tail (last 50%) and the
  learning window (first update to where the baseline's seed-mean eval curve first reaches
  random + 0.9 x (final - random)).
- Per criterion, a Welch t interval at level 1 - 2 alpha' (alpha' = alpha / looks) on the difference of
  seed means, p minus baseline, is compared with the declared margin M: ``equivalent`` when it lies
  inside the margin (two one-sided tests at alpha'), ``different`` when it lies entirely beyond it,
  ``inconclusive`` otherwise, ``insufficient`` with fewer than MIN_SEEDS seeds on a side. Return may
  rise and variability may fall: only the harmful side of those two has a margin.
- A metric is the most serious of its criteria's verdicts (different > insufficient > inconclusive >
  equivalent); p* is the last p of the walk p = 1, the next lower p, ... that is equivalent on all six
  metrics, stopping at the first that is not.
"""

from __future__ import annotations

import enum
import math
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from scipy import stats

from study.names import STATUS_COMPLETED, STATUS_DIVERGED
from study.margins import LOG_LEVEL_METRICS, EnvFacts, Margins
from trainables.ppo.metrics import EVAL_RETURN, RETURN_MEAN, STABILITY_METRICS

PAPER_P_STAR = 0.75
"""The paper's reported threshold: the lowest p at which all six metrics still agree with vanilla PPO."""

DEFAULT_ALPHA = 0.05
"""The study's overall error rate of an equivalence claim (split over the planned looks)."""

BASELINE_P = 1.0
"""The p every other p is compared with (vanilla PPO)."""

MIN_SEEDS = 3
"""Fewest seeds per side for a verdict: a Welch interval from 2 seeds has about 1 degree of freedom
(t_0.95 = 6.3) and says nothing; fewer gives ``insufficient``."""

POWER = 0.8
"""Power that ``seeds_needed`` plans for."""

SEEDS_CAP = 100
"""Largest seeds per side ``seeds_needed`` reports; beyond it the answer is null with a reason."""

RUN_STATUSES: tuple[str, ...] = (STATUS_COMPLETED, STATUS_DIVERGED)
"""Statuses of a run the analysis takes; a diverged seed is an outcome (see SeedRun)."""

_VARIABILITY_FLOOR = 1e-12
"""Floor of a per-seed variability before its log: a constant history (V = 0) stays finite, and two
constant groups compare as equal instead of as NaN."""


class ThresholdError(ValueError):
    """The input cannot be analysed (no baseline, bad alpha); the message says what."""


class ThresholdWarning(UserWarning):
    """The analysis went on, but some verdicts rest on less data than the runs promised."""


class Verdict(str, enum.Enum):
    """Outcome of one criterion, metric or p compared with p = 1."""

    EQUIVALENT = "equivalent"
    DIFFERENT = "different"
    INCONCLUSIVE = "inconclusive"
    INSUFFICIENT = "insufficient"


VERDICT_PRECEDENCE: tuple[Verdict, ...] = (
    Verdict.DIFFERENT, Verdict.INSUFFICIENT, Verdict.INCONCLUSIVE, Verdict.EQUIVALENT,
)
"""How criteria combine into a metric (and metrics into a p): the first verdict of this order that any of
them has. A shown difference settles it; missing data outranks an open interval because more seeds are
needed either way, and says so louder; equivalence needs every part."""


class Harm(str, enum.Enum):
    """Which direction of a difference (p minus baseline) counts against p."""

    BOTH = "both"
    """Level criteria: a drift either way."""
    DECREASE = "decrease"
    """Final return: only a drop (a higher return is never a failure)."""
    INCREASE = "increase"
    """Variability: only more noise (a steadier metric is never a failure)."""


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
class SeedRun:
    """One seed's run: every logged metric's history and how the run ended.

    A ``diverged`` run is an outcome, not missing data: its final return counts as the environment's
    random-policy return (a failed seed); its other metrics use what it logged before diverging, and a
    window it did not reach has no value for it (noted). Non-finite values (the divergence row) are
    dropped from every window.
    """

    histories: Mapping[str, History]
    """Metric name -> History."""
    status: str = STATUS_COMPLETED
    """``completed`` or ``diverged``."""

    def __post_init__(self) -> None:
        if self.status not in RUN_STATUSES:
            raise ThresholdError(f"SeedRun.status must be one of {', '.join(RUN_STATUSES)}, got "
                                 f"{self.status!r} (runs stopped by a scheduler or failed are left out "
                                 "by the loader)")

    @property
    def last_step(self) -> float:
        """Largest env_steps any of its histories reached (0 if none)."""
        return max((float(np.max(h.steps)) for h in self.histories.values() if len(h.steps)), default=0.0)


@dataclass(frozen=True)
class Windows:
    """Where the per-seed statistics are taken, as fractions of the environment's training budget.

    The budget is the largest env_steps any run of the environment logged.
    """

    final_fraction: float = 0.2
    """Final return: the evaluations at env_steps >= (1 - final_fraction) x budget."""
    tail_fraction: float = 0.5
    """Tail window: env_steps >= (1 - tail_fraction) x budget."""
    learning_level: float = 0.9
    """Learning window ends where the baseline's seed-mean eval curve first reaches
    random + learning_level x (baseline final return - random)."""
    min_values: int = 5
    """Fewest values a seed needs in a window for a level or variability; fewer: no value for that seed."""

    def __post_init__(self) -> None:
        for name in ("final_fraction", "tail_fraction", "learning_level"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ThresholdError(f"Windows.{name} must be in (0, 1], got {value}")
        if self.min_values < 3:
            raise ThresholdError(f"Windows.min_values must be >= 3 (a variability needs 2 differences), "
                                 f"got {self.min_values}")


class Span(NamedTuple):
    """A window of env_steps, both ends included."""

    start: float
    end: float


@dataclass(frozen=True)
class SeedsNeeded:
    """Seeds per side that would give POWER at the observed SDs, assuming the observed difference is true."""

    n: int | None
    """Seeds per side (both sides equal); None when no n up to the cap settles it (see note)."""
    note: str
    """What was assumed, or why n is None."""


@dataclass(frozen=True)
class CriterionResult:
    """One criterion of one metric at one p: estimate and CI of p minus baseline, margin, verdict."""

    metric: str
    """Metric name as logged."""
    name: str
    """``final_return``, ``level_tail``, ``level_learning``, ``variability_tail`` or ``variability_learning``."""
    window: str
    """``final``, ``tail`` or ``learning``."""
    scale: str
    """``difference`` (of seed means) or ``log ratio`` (difference of seed means of logs)."""
    harm: Harm
    """Which direction of the estimate counts against p."""
    verdict: Verdict
    estimate: float
    """Seed mean of p minus seed mean of the baseline (NaN if a side has no seed)."""
    ci_low: float
    ci_high: float
    """Welch t interval at level 1 - 2 alpha' (NaN when insufficient)."""
    margin: float
    """Declared margin on the estimate's scale (NaN if it cannot be formed; the note says why)."""
    n_p: int
    n_baseline: int
    """Seeds with a value on each side."""
    sd_p: float
    sd_baseline: float
    """Across-seed SDs (ddof=1) of the per-seed values."""
    df: float
    """Welch-Satterthwaite degrees of freedom (inf when both SDs are 0)."""
    values_p: tuple[int, int]
    values_baseline: tuple[int, int]
    """(fewest, most) values a seed had in the window, per side (0, 0 if none)."""
    seeds_needed: SeedsNeeded | None
    """For inconclusive criteria only."""
    note: str = ""
    """Why a verdict is insufficient, or what else the reader must know."""

    @property
    def badness(self) -> float:
        """How far the interval reaches into the harmful side, in margins (> 1: past the margin)."""
        if not (math.isfinite(self.ci_low) and math.isfinite(self.margin)) or self.margin <= 0:
            return math.nan
        if self.harm is Harm.DECREASE:
            return -self.ci_low / self.margin
        if self.harm is Harm.INCREASE:
            return self.ci_high / self.margin
        return max(abs(self.ci_low), abs(self.ci_high)) / self.margin


@dataclass(frozen=True)
class MetricVerdict:
    """Verdict of one metric at one p, from its criteria; ``deciding`` is the criterion that sets it."""

    metric: str
    p: float
    verdict: Verdict
    deciding: CriterionResult
    criteria: tuple[CriterionResult, ...]

    @property
    def estimate(self) -> float:
        return self.deciding.estimate

    @property
    def ci(self) -> tuple[float, float]:
        return self.deciding.ci_low, self.deciding.ci_high

    @property
    def margin(self) -> float:
        return self.deciding.margin

    @property
    def seeds(self) -> tuple[int, int]:
        return self.deciding.n_p, self.deciding.n_baseline

    @property
    def seeds_needed(self) -> int | None:
        """For an inconclusive metric: the largest seeds needed over its inconclusive criteria (None if
        the metric is not inconclusive, or any of them cannot be settled within the cap)."""
        needed = [c.seeds_needed for c in self.criteria if c.verdict is Verdict.INCONCLUSIVE]
        if self.verdict is not Verdict.INCONCLUSIVE or not needed or any(s is None or s.n is None for s in needed):
            return None
        return max(s.n for s in needed if s is not None and s.n is not None)


@dataclass(frozen=True)
class DivergedSeed:
    """A seed whose run diverged: where its histories end."""

    p: float
    seed: int
    last_env_steps: float


@dataclass(frozen=True)
class EnvResult:
    """Result for one environment."""

    env_id: str
    p_values: tuple[float, ...]
    """Tested fractions below 1, descending."""
    verdicts: Mapping[tuple[float, str], MetricVerdict]
    """(p, metric) -> verdict."""
    p_star: float
    """Lowest p of the walk down from 1 such that it and every larger p are equivalent on all six
    metrics; 1.0 if the first p below 1 is not."""
    p_different: float | None
    """Largest tested p shown different on some metric (p* lies in [p_different, p*]); None if none."""
    stop_p: float | None
    """The p where the walk stopped (the first not equivalent); None if every tested p is equivalent."""
    stop_verdict: Verdict | None
    """The stop p's verdict over all six metrics."""
    stop_metric: str | None
    stop_criterion: str | None
    """The metric and criterion that set the stop p's verdict."""
    stop_reason: str
    """One line: where and why the walk stopped."""
    non_monotone: tuple[float, ...]
    """p values below the stop that are equivalent on all six metrics (the curve is not monotone)."""
    n_seeds: Mapping[float, int]
    """Seeds per p (runs of any status), baseline included."""
    facts: EnvFacts
    budget: float
    """Largest env_steps logged by any run of the environment."""
    windows: Mapping[str, Span | None]
    """``final``, ``tail``, ``learning`` (None when the baseline does not beat random)."""
    learning_target: float
    """Return the learning window's end is defined by (NaN if undefined)."""
    diverged: tuple[DivergedSeed, ...]
    notes: tuple[str, ...]
    alpha_per_look: float
    paper_p_star: float = PAPER_P_STAR

    def row_verdict(self, p: float) -> Verdict:
        """The verdict of p over all six metrics."""
        return combine([self.verdicts[(p, m)].verdict for m in STABILITY_METRICS])


@dataclass(frozen=True)
class ThresholdAnalysis:
    """Results of all environments, with the margins and error rates used and the warnings raised."""

    envs: Mapping[str, EnvResult]
    margins: Margins
    alpha: float
    looks: int
    windows: Windows
    warnings: tuple[str, ...]

    @property
    def alpha_per_look(self) -> float:
        """Bonferroni share of alpha per planned look: alpha / looks."""
        return self.alpha / self.looks

    @property
    def ci_level(self) -> float:
        """Level of every interval: 1 - 2 alpha / looks (two one-sided tests at alpha / looks)."""
        return 1.0 - 2.0 * self.alpha_per_look

    def to_summary(self, experiment: str) -> dict[str, Any]:
        """The content of summary.json (NaN written as null); shape in docs/analysis.md."""
        return {
            "experiment": experiment,
            "alpha": self.alpha,
            "looks": self.looks,
            "alpha_per_look": self.alpha_per_look,
            "ci_level": self.ci_level,
            "min_seeds": MIN_SEEDS,
            "power": POWER,
            "margins": self.margins.to_dict(),
            "windows": {"final_fraction": self.windows.final_fraction,
                        "tail_fraction": self.windows.tail_fraction,
                        "learning_level": self.windows.learning_level,
                        "min_values": self.windows.min_values},
            "envs": {env_id: _env_summary(env) for env_id, env in self.envs.items()},
        }


# -- statistics ----------------------------------------------------------------------------------------

class WelchInterval(NamedTuple):
    """Welch t interval of mean(x_p) - mean(x_1)."""

    estimate: float
    low: float
    high: float
    se: float
    df: float


def welch_interval(x_p: np.ndarray, x_1: np.ndarray, level: float) -> WelchInterval:
    """Two-sided ``level`` Welch t interval of mean(x_p) - mean(x_1); x_p, x_1 shape (n_p,), (n_1,), n >= 2.

    Degrees of freedom by Welch-Satterthwaite. Both SDs 0 gives the point interval [d, d] (no noise:
    the data are exact), df = inf.
    """
    x_p, x_1 = np.asarray(x_p, dtype=float), np.asarray(x_1, dtype=float)
    a = float(np.var(x_p, ddof=1)) / x_p.size
    b = float(np.var(x_1, ddof=1)) / x_1.size
    d = float(np.mean(x_p) - np.mean(x_1))
    se = math.sqrt(a + b)
    if se == 0.0:
        return WelchInterval(d, d, d, 0.0, math.inf)
    df = (a + b) ** 2 / (a * a / (x_p.size - 1) + b * b / (x_1.size - 1))
    half = float(stats.t.ppf(0.5 + level / 2.0, df)) * se
    return WelchInterval(d, d - half, d + half, se, df)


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


def _one_sided_power(shift: float, se: float, df: float, t_crit: float) -> float:
    """P(estimate / se crosses t_crit) for a t test whose true standardized shift is shift / se."""
    return float(stats.nct.sf(t_crit, df, shift / se))


def criterion_power(
    delta: float, margin: float, sd_p: float, sd_1: float, n: int, harm: Harm, alpha: float
) -> float:
    """Power with n seeds per side to settle the criterion, if the true difference is ``delta``.

    Inside the equivalence region (|delta| < M for ``both``, delta > -M for ``decrease``, delta < M
    for ``increase``) it is the power to show equivalence, otherwise the power to show a difference.
    One-sided tests at alpha on the Welch statistic with n per side: SE = sqrt((sd_p^2 + sd_1^2) / n),
    df = (sd_p^2 + sd_1^2)^2 (n - 1) / (sd_p^4 + sd_1^4), power = P(noncentral t(df, shift / SE) >
    t_{1-alpha, df}). Two-sided equivalence (TOST) needs both one-sided tests:
    power = max(0, P_lower + P_upper - 1), the standard Bonferroni-type bound (exact when the two
    failures exclude each other, a slight underestimate otherwise: tests/test_threshold_power.py
    checks it by simulation).
    """
    var = sd_p * sd_p + sd_1 * sd_1
    if var <= 0.0:
        return math.nan
    se = math.sqrt(var / n)
    df = var * var * (n - 1) / (sd_p ** 4 + sd_1 ** 4)
    t_crit = float(stats.t.ppf(1.0 - alpha, df))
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

    Assumes the observed difference ``delta`` and SDs are the truth. A delta on the margin's edge can
    never be settled; beyond the cap the answer is None with the reason.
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
        return SeedsNeeded(high, f"{power:.0%} power to show {goal} if the true difference is the "
                                 f"estimate {delta:.4g} (SDs {sd_p:.3g}, {sd_1:.3g})")
    return SeedsNeeded(None, f"more than {cap} seeds per side for {power:.0%} power to show {goal} if the "
                             f"true difference is the estimate {delta:.4g}")


def combine(verdicts: Iterable[Verdict]) -> Verdict:
    """The first verdict of VERDICT_PRECEDENCE present (EQUIVALENT for an empty input is never used)."""
    present = set(verdicts)
    for verdict in VERDICT_PRECEDENCE:
        if verdict in present:
            return verdict
    raise ThresholdError("combine() needs at least one verdict")


# -- per-seed reductions -------------------------------------------------------------------------------

def variability(values: np.ndarray) -> float:
    """Update-to-update noise SD: std(diff(x), ddof=1) / sqrt(2); NaN for fewer than 3 values.

    First differences take out a slow trend, so a learning curve that rises steadily is not mistaken
    for a noisy one; the sqrt(2) makes it the per-update noise SD for white noise.
    """
    values = np.asarray(values, dtype=float)
    if values.size < 3:
        return math.nan
    return float(np.std(np.diff(values), ddof=1) / math.sqrt(2.0))


def window_values(history: History, span: Span) -> np.ndarray:
    """Finite values logged at span.start <= env_steps <= span.end, in env_steps order; shape (k,)."""
    steps = np.asarray(history.steps, dtype=float)
    values = np.asarray(history.values, dtype=float)
    order = np.argsort(steps, kind="stable")
    steps, values = steps[order], values[order]
    keep = (steps >= span.start) & (steps <= span.end) & np.isfinite(values)
    return values[keep]


def final_return(run: SeedRun, span: Span, random_return: float) -> tuple[float, int]:
    """(per-seed final return, evaluations used): the mean of the evaluations inside ``span``.

    A diverged run counts as ``random_return`` (a failed seed); a run without an evaluation in the
    span gives NaN. Mean rather than IQM: each evaluation is already a mean over episodes, a collapse
    late in training is an outcome that should count, and the t interval works on seed means.
    """
    if run.status == STATUS_DIVERGED:
        return random_return, 0
    history = run.histories.get(EVAL_RETURN)
    if history is None:
        return math.nan, 0
    values = window_values(history, span)
    return (float(np.mean(values)) if values.size else math.nan), int(values.size)


def union_grid(histories: Sequence[History]) -> tuple[np.ndarray, np.ndarray]:
    """(grid, values): every seed linearly interpolated onto the sorted union of the seeds' env_steps,
    each within its own range only (NaN outside it; non-finite values dropped first). Shapes (G,) and
    (S, G) for S seeds with a finite value (one all-NaN row when none has)."""
    cleaned = []
    for h in histories:
        steps, values = np.asarray(h.steps, dtype=float), np.asarray(h.values, dtype=float)
        keep = np.isfinite(values)
        order = np.argsort(steps[keep], kind="stable")
        if keep.sum():
            cleaned.append((steps[keep][order], values[keep][order]))
    grid = np.unique(np.concatenate([s for s, _ in cleaned])) if cleaned else np.zeros(0)
    y = np.full((max(len(cleaned), 1), grid.size), np.nan)
    for i, (s, v) in enumerate(cleaned):
        inside = (grid >= s[0]) & (grid <= s[-1])
        y[i, inside] = np.interp(grid[inside], s, v)
    return grid, y


def seed_mean_curve(histories: Sequence[History]) -> tuple[np.ndarray, np.ndarray]:
    """(grid, mean): the seeds on their union grid (:func:`union_grid`), averaged over the seeds present
    at each point; shape (G,)."""
    grid, y = union_grid(histories)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return grid, np.nanmean(y, axis=0)


# -- one environment -----------------------------------------------------------------------------------

_LEVEL_WINDOWS: tuple[str, ...] = ("tail", "learning")


def _range(counts: Sequence[int]) -> tuple[int, int]:
    return (min(counts), max(counts)) if counts else (0, 0)


@dataclass
class _Sample:
    """Per-seed values of one criterion on one side, with the window counts behind them."""

    values: dict[int, float] = field(default_factory=dict)
    counts: list[int] = field(default_factory=list)

    def array(self) -> np.ndarray:
        return np.array([self.values[s] for s in sorted(self.values)], dtype=float)


def _judge(
    metric: str, name: str, window: str, scale: str, harm: Harm, x_p: _Sample, x_1: _Sample, margin: float,
    level: float, alpha_per_look: float, note: str = "",
) -> CriterionResult:
    a, b = x_p.array(), x_1.array()
    sd_p = float(np.std(a, ddof=1)) if a.size >= 2 else math.nan
    sd_1 = float(np.std(b, ddof=1)) if b.size >= 2 else math.nan
    estimate = float(np.mean(a) - np.mean(b)) if a.size and b.size else math.nan
    common = dict(metric=metric, name=name, window=window, scale=scale, harm=harm, estimate=estimate,
                  margin=margin, n_p=int(a.size), n_baseline=int(b.size), sd_p=sd_p, sd_baseline=sd_1,
                  values_p=_range(x_p.counts), values_baseline=_range(x_1.counts))
    reasons = [note] if note else []
    if min(a.size, b.size) < MIN_SEEDS:
        reasons.insert(0, f"{a.size} seed(s) at p and {b.size} at the baseline with a value; "
                          f"a verdict needs >= {MIN_SEEDS} on each side")
    if not math.isfinite(margin):
        reasons.insert(0, "no margin")
    if min(a.size, b.size) < MIN_SEEDS or not math.isfinite(margin):
        return CriterionResult(**common, verdict=Verdict.INSUFFICIENT, ci_low=math.nan, ci_high=math.nan,
                               df=math.nan, seeds_needed=None, note="; ".join(reasons))
    ci = welch_interval(a, b, level)
    verdict = decide(ci.low, ci.high, margin, harm)
    needed = (seeds_needed(estimate, margin, sd_p, sd_1, harm, alpha_per_look)
              if verdict is Verdict.INCONCLUSIVE else None)
    return CriterionResult(**common, verdict=verdict, ci_low=ci.low, ci_high=ci.high, df=ci.df,
                           seeds_needed=needed, note=note)


def _deciding(criteria: Sequence[CriterionResult], verdict: Verdict) -> CriterionResult:
    """The criterion behind a metric's verdict: of those with that verdict, the one reaching furthest
    into the harmful side (the first in order for insufficient)."""
    same = [c for c in criteria if c.verdict is verdict]
    if verdict is Verdict.INSUFFICIENT:
        return same[0]
    return max(same, key=lambda c: c.badness if math.isfinite(c.badness) else -math.inf)


def analyse_env(
    env_id: str, runs: Mapping[RunKey, SeedRun], facts: EnvFacts, margins: Margins, alpha_per_look: float,
    windows: Windows, notes: list[str],
) -> EnvResult:
    """Verdicts and p* for one environment; ``runs`` holds only that environment's runs."""
    p_found = sorted({k.p for k in runs}, reverse=True)
    if BASELINE_P not in p_found:
        raise ThresholdError(f"env {env_id!r}: no baseline runs with p = 1; found p = "
                             + ", ".join(f"{p:g}" for p in p_found))
    level = 1.0 - 2.0 * alpha_per_look
    env_notes: list[str] = []

    def note(text: str) -> None:
        env_notes.append(text)
        notes.append(f"env {env_id!r}: {text}")

    n_seeds = {p: len({k.seed for k in runs if k.p == p}) for p in p_found}
    few = [f"p={p:g}: {n}" for p, n in n_seeds.items() if n < MIN_SEEDS]
    if few:
        note(f"a verdict needs >= {MIN_SEEDS} seeds per side ({', '.join(few)} seed(s)): those comparisons "
             "are insufficient")
    budget = max(run.last_step for run in runs.values())
    diverged = tuple(DivergedSeed(k.p, k.seed, run.last_step) for k, run in sorted(runs.items())
                     if run.status == STATUS_DIVERGED)
    for d in diverged:
        note(f"p={d.p:g} seed={d.seed} diverged at {d.last_env_steps:g} env_steps: final return counted as "
             f"the random-policy return {facts.random_return:g}; its windows use what it logged before")
    for metric in STABILITY_METRICS:
        if not any(metric in run.histories for run in runs.values()):
            note(f"metric {metric!r} is missing from every run: its criteria are insufficient")

    # Final return per seed.
    final_span = Span((1.0 - windows.final_fraction) * budget, budget)
    finals: dict[float, _Sample] = {p: _Sample() for p in p_found}
    for key, run in sorted(runs.items()):
        value, count = final_return(run, final_span, facts.random_return)
        if math.isfinite(value):
            finals[key.p].values[key.seed] = value
            finals[key.p].counts.append(count)
        else:
            note(f"p={key.p:g} seed={key.seed}: no eval_return in the final window "
                 f"[{final_span.start:g}, {final_span.end:g}] (run ends at {run.last_step:g}); left out of "
                 "final_return")
    base_final = float(np.mean(list(finals[BASELINE_P].values.values()))) if finals[BASELINE_P].values \
        else math.nan
    return_margin = margins.return_margin(base_final, facts.random_return)
    return_note = ""
    if not math.isfinite(return_margin):
        return_note = (f"the baseline's final return {base_final:.4g} does not beat the random policy's "
                       f"{facts.random_return:.4g}: no return margin")
        note(return_note)

    # Windows: the tail, and the learning window from the baseline's seed-mean eval curve.
    spans: dict[str, Span | None] = {"final": final_span, "tail": Span((1.0 - windows.tail_fraction) * budget,
                                                                         budget)}
    target = math.nan
    learning: Span | None = None
    if math.isfinite(return_margin):
        target = facts.random_return + windows.learning_level * (base_final - facts.random_return)
        grid, curve = seed_mean_curve([run.histories[EVAL_RETURN] for k, run in runs.items()
                                       if k.p == BASELINE_P and EVAL_RETURN in run.histories])
        reached = np.nonzero(curve >= target)[0]
        if reached.size:
            learning = Span(0.0, float(grid[reached[0]]))
        else:
            note(f"the baseline's seed-mean eval curve never reaches {target:.4g}: no learning window")
    else:
        note("no learning window (the baseline does not beat the random policy)")
    spans["learning"] = learning

    # Level and variability per seed, window and metric.
    per_seed: dict[tuple[str, str, str, float], _Sample] = {}
    window_notes: dict[tuple[str, str], list[str]] = {}
    return_scale: dict[str, float | None] = {}
    for window in _LEVEL_WINDOWS:
        span = spans[window]
        scales = []
        for key, run in sorted(runs.items()):
            for metric in (m for m in STABILITY_METRICS if m != EVAL_RETURN):
                lvl = per_seed.setdefault(("level", window, metric, key.p), _Sample())
                var = per_seed.setdefault(("variability", window, metric, key.p), _Sample())
                history = run.histories.get(metric)
                if span is None or history is None:
                    continue
                values = window_values(history, span)
                where = f"p={key.p:g} seed={key.seed}"
                if values.size < windows.min_values:
                    why = ("diverged before it" if run.status == STATUS_DIVERGED and run.last_step < span.end
                           else "too few")
                    window_notes.setdefault((metric, window), []).append(f"{where}: {values.size} ({why})")
                    continue
                mean = float(np.mean(values))
                if metric in LOG_LEVEL_METRICS:
                    if mean > 0:
                        lvl.values[key.seed] = math.log(mean)
                        lvl.counts.append(int(values.size))
                    else:
                        window_notes.setdefault((metric, window), []).append(
                            f"{where}: level {mean:.3g} <= 0, no log ratio")
                else:
                    lvl.values[key.seed] = mean
                    lvl.counts.append(int(values.size))
                var.values[key.seed] = math.log(max(variability(values), _VARIABILITY_FLOOR))
                var.counts.append(int(values.size))
            if key.p == BASELINE_P and span is not None:
                rm = run.histories.get(RETURN_MEAN)
                rm_values = window_values(rm, span) if rm is not None else np.zeros(0)
                scales.append(float(np.mean(np.abs(rm_values))) if rm_values.size else math.nan)
        if scales and all(math.isfinite(s) for s in scales):
            return_scale[window] = float(np.mean(scales))
        else:
            return_scale[window] = None
            if span is not None:
                fallback = margins.value_bias_fallback
                note(f"{window} window: a baseline run lacks {RETURN_MEAN!r} there, so the value_bias margin "
                     + (f"is the declared value_bias_fallback {fallback:g}" if fallback is not None
                        else "cannot be formed (declare value_bias_fallback): value_bias criteria insufficient"))
    for (metric, window), items in sorted(window_notes.items()):
        note(f"{metric} {window} window: seeds without a value (values in the window, need "
             f">= {windows.min_values}): " + ", ".join(items))

    # Criteria per p.
    p_values = tuple(p for p in p_found if p < BASELINE_P)
    verdicts: dict[tuple[float, str], MetricVerdict] = {}
    for p in p_values:
        for metric in STABILITY_METRICS:
            results: list[CriterionResult] = []
            if metric == EVAL_RETURN:
                results.append(_judge(metric, "final_return", "final", "difference", Harm.DECREASE, finals[p],
                                      finals[BASELINE_P], return_margin, level, alpha_per_look, return_note))
            else:
                for kind in ("level", "variability"):
                    for window in _LEVEL_WINDOWS:
                        if spans[window] is None:
                            margin, why = math.nan, f"no {window} window"
                        elif kind == "variability":
                            margin, why = margins.variability_margin, ""
                        else:
                            margin = margins.level_margin(metric, facts, return_scale[window])
                            why = "" if math.isfinite(margin) else "no value_bias margin (see notes)"
                        log_scale = kind == "variability" or metric in LOG_LEVEL_METRICS
                        results.append(_judge(
                            metric, f"{kind}_{window}", window, "log ratio" if log_scale else "difference",
                            Harm.INCREASE if kind == "variability" else Harm.BOTH,
                            per_seed[(kind, window, metric, p)], per_seed[(kind, window, metric, BASELINE_P)],
                            margin, level, alpha_per_look, why))
            verdict = combine(c.verdict for c in results)
            verdicts[(p, metric)] = MetricVerdict(metric, p, verdict, _deciding(results, verdict), tuple(results))

    # Fixed-sequence walk down from p = 1: every p >= p* is equivalent at level alpha without correction,
    # because each test is only looked at once all tests before it have rejected (Maurer et al. 1995).
    p_star, stop_p = BASELINE_P, None
    for p in p_values:
        if combine(verdicts[(p, m)].verdict for m in STABILITY_METRICS) is Verdict.EQUIVALENT:
            p_star = p
            continue
        stop_p = p
        break
    different = [p for p in p_values if any(verdicts[(p, m)].verdict is Verdict.DIFFERENT
                                            for m in STABILITY_METRICS)]
    p_different = max(different) if different else None
    stop_verdict = stop_metric = stop_criterion = None
    if stop_p is None:
        stop_reason = (f"every tested p is equivalent on all six metrics (down to p = {p_values[-1]:g})"
                       if p_values else "no p below 1 was tested")
        non_monotone: tuple[float, ...] = ()
    else:
        row = [verdicts[(stop_p, m)] for m in STABILITY_METRICS]
        stop_verdict = combine(v.verdict for v in row)
        first = max((v for v in row if v.verdict is stop_verdict),
                    key=lambda v: v.deciding.badness if math.isfinite(v.deciding.badness) else -math.inf)
        stop_metric, stop_criterion = first.metric, first.deciding.name
        others = [f"{v.metric} {v.deciding.name} {v.verdict.value}" for v in row
                  if v.verdict is not Verdict.EQUIVALENT and v is not first]
        stop_reason = (f"p = {stop_p:g}: {stop_metric} {stop_criterion} {stop_verdict.value}"
                       + (f" (also {', '.join(others)})" if others else ""))
        non_monotone = tuple(p for p in p_values if p < stop_p and combine(
            verdicts[(p, m)].verdict for m in STABILITY_METRICS) is Verdict.EQUIVALENT)
        if non_monotone:
            note("p = " + ", ".join(f"{p:g}" for p in non_monotone) + f" below the stop at p = {stop_p:g} "
                 "look equivalent on all six metrics (non-monotone); the fixed-sequence walk does not "
                 "claim them")
    return EnvResult(env_id, p_values, verdicts, p_star, p_different, stop_p, stop_verdict, stop_metric,
                     stop_criterion, stop_reason, non_monotone, n_seeds, facts, budget, spans, target, diverged,
                     tuple(env_notes), alpha_per_look)


def analyse(
    runs: Mapping[RunKey, SeedRun],
    facts: Mapping[str, EnvFacts],
    margins: Margins | None = None,
    alpha: float = DEFAULT_ALPHA,
    looks: int = 1,
    windows: Windows | None = None,
) -> ThresholdAnalysis:
    """Analyse every environment in ``runs`` ((env_id, p, seed) -> SeedRun).

    ``facts``: env_id -> EnvFacts for every environment in runs (study.margins.env_facts gives them).
    ``alpha``: error rate of each equivalence claim; ``looks``: planned analyses of a growing seed set
    (each uses alpha / looks, Bonferroni; 1 for a fixed seed list). Raises ThresholdError for input that
    cannot be analysed; issues a ThresholdWarning (also kept in ``warnings``) for every note.
    """
    margins = margins or Margins()
    windows = windows or Windows()
    if not 0.0 < alpha < 0.5:
        raise ThresholdError(f"alpha must be in (0, 0.5), got {alpha}")
    if isinstance(looks, bool) or not isinstance(looks, int) or looks < 1:
        raise ThresholdError(f"looks must be an integer >= 1 (planned seed waves), got {looks!r}")
    if not runs:
        raise ThresholdError("no runs to analyse")
    for key, run in runs.items():
        if not isinstance(run, SeedRun):
            raise ThresholdError(f"run {key}: expected a SeedRun, got {type(run).__name__}")
    notes: list[str] = []
    envs: dict[str, EnvResult] = {}
    for env_id in sorted({k.env_id for k in runs}):
        if env_id not in facts:
            raise ThresholdError(f"no EnvFacts for env {env_id!r} (facts given for: "
                                 f"{', '.join(sorted(facts)) or 'none'}); study.margins.env_facts measures them")
        env_runs = {k: v for k, v in runs.items() if k.env_id == env_id}
        envs[env_id] = analyse_env(env_id, env_runs, facts[env_id], margins, alpha / looks, windows, notes)
    for text in notes:
        warnings.warn(text, ThresholdWarning, stacklevel=2)
    return ThresholdAnalysis(envs, margins, alpha, looks, windows, tuple(notes))


def open_p(env_result: EnvResult) -> tuple[float, ...]:
    """The p values whose verdict can still change p* (descending), for the next wave of seeds.

    Every p above the stop is equivalent and a ``different`` stop is settled, so the only open p is an
    ``inconclusive`` or ``insufficient`` stop; the baseline 1.0 is included whenever any p is open,
    since it enters every comparison. Empty when p* is settled.
    """
    if env_result.stop_p is None or env_result.stop_verdict is Verdict.DIFFERENT:
        return ()
    return (BASELINE_P, env_result.stop_p)


# -- summary.json --------------------------------------------------------------------------------------

def _num(x: float | None) -> float | None:
    """JSON has no NaN or inf: those become null."""
    return None if x is None or not math.isfinite(x) else float(x)


def _criterion_summary(c: CriterionResult) -> dict[str, Any]:
    return {
        "verdict": c.verdict.value, "estimate": _num(c.estimate), "ci": [_num(c.ci_low), _num(c.ci_high)],
        "margin": _num(c.margin), "seeds": [c.n_p, c.n_baseline],
        "seeds_needed": c.seeds_needed.n if c.seeds_needed else None,
        "seeds_needed_note": c.seeds_needed.note if c.seeds_needed else None,
        "window": c.window, "scale": c.scale, "harm": c.harm.value,
        "sd": [_num(c.sd_p), _num(c.sd_baseline)], "df": _num(c.df),
        "values_per_seed": {"p": list(c.values_p), "baseline": list(c.values_baseline)},
        "note": c.note or None,
    }


def _env_summary(env: EnvResult) -> dict[str, Any]:
    verdicts: dict[str, dict[str, Any]] = {}
    for (p, metric), v in env.verdicts.items():
        verdicts.setdefault(f"{p:g}", {})[metric] = {
            "verdict": v.verdict.value, "criterion": v.deciding.name, "estimate": _num(v.estimate),
            "ci": [_num(v.ci[0]), _num(v.ci[1])], "margin": _num(v.margin), "seeds": list(v.seeds),
            "seeds_needed": v.seeds_needed,
            "criteria": {c.name: _criterion_summary(c) for c in v.criteria},
        }
    return {
        "p_star": env.p_star, "p_different": env.p_different, "stop_reason": env.stop_reason,
        "stop": None if env.stop_p is None else {
            "p": env.stop_p, "verdict": env.stop_verdict.value if env.stop_verdict else None,
            "metric": env.stop_metric, "criterion": env.stop_criterion},
        "non_monotone": list(env.non_monotone), "open_p": list(open_p(env)),
        "paper_p_star": env.paper_p_star,
        "seeds": {f"{p:g}": n for p, n in sorted(env.n_seeds.items(), reverse=True)},
        "random_return": env.facts.random_return, "random_return_source": env.facts.source,
        "action_dims": env.facts.action_dims, "budget_env_steps": env.budget,
        "windows": {name: (None if span is None else [span.start, span.end]) for name, span in env.windows.items()},
        "learning_target_return": _num(env.learning_target),
        "diverged": [{"p": d.p, "seed": d.seed, "last_env_steps": d.last_env_steps} for d in env.diverged],
        "notes": list(env.notes),
        "verdicts": verdicts,
    }


__all__ = [
    "BASELINE_P", "MIN_SEEDS", "PAPER_P_STAR", "CriterionResult", "EnvResult", "Harm", "History", "MetricVerdict",
    "RunKey", "SeedRun", "SeedsNeeded", "Span", "ThresholdAnalysis", "ThresholdError", "ThresholdWarning",
    "Verdict", "Windows", "analyse", "combine", "criterion_power", "decide", "final_return", "open_p",
    "seeds_needed", "variability", "welch_interval", "window_values",
]
