"""The shapes of the threshold analysis: its inputs (runs, histories), verdicts and results, and its constants.

No computation beyond small derived properties: the statistics are in :mod:`analysis.statistics`, the
per-seed reductions and criteria in :mod:`analysis.criteria`, the walks in :mod:`analysis.walk`.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from analysis.margins import EnvFacts, Margins
from records.names import STATUS_COMPLETED, STATUS_DIVERGED
from trainables.ppo.metrics import KL, KL_AFTER, STABILITY_METRICS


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

KL_ESTIMATES: tuple[str, ...] = (KL_AFTER, KL)
"""Which logged KL the ``kl`` criteria judge: ``kl_after`` (old vs new policy over the whole rollout after
the update; the default) or ``kl`` (the paper's in-update estimate, which falls with the number of
optimizer steps, so a method that takes fewer steps shows a lower kl for that reason alone)."""
DEFAULT_KL_ESTIMATE = KL_AFTER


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
    NOT_DECIDABLE = "not decidable"
    """No number of seeds can settle it (a window too short for the statistic, a baseline no better than
    random, a margin that cannot be formed): named with why, and it adds no seed wave."""


VERDICT_PRECEDENCE: tuple[Verdict, ...] = (
    Verdict.DIFFERENT, Verdict.INSUFFICIENT, Verdict.INCONCLUSIVE, Verdict.NOT_DECIDABLE, Verdict.EQUIVALENT,
)
"""How metrics combine into a p (and decidable criteria into a metric): the first verdict of this order
that any of them has. A shown difference settles it; missing data outranks an open interval because more
seeds are needed either way, and says so louder; equivalence needs every part. Within a metric a
not-decidable criterion is left out when the metric has a decidable one (a learning window too short to
judge does not block the tail's verdict); a metric with none is not decidable, and so is its p."""


def combine(verdicts: Iterable[Verdict]) -> Verdict:
    """The first verdict of VERDICT_PRECEDENCE present."""
    present = set(verdicts)
    for verdict in VERDICT_PRECEDENCE:
        if verdict in present:
            return verdict
    raise ThresholdError("combine() needs at least one verdict")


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
    """Seeds per side that would give POWER at the observed SDs, for an assumed true difference (the
    observed estimate: plug-in; 0: design)."""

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
    """``difference`` (of seed means), ``log ratio`` (difference of seed means of logs) or ``ratio of
    means`` (Fieller's interval of the ratio of arithmetic seed means, on the log scale)."""
    harm: Harm
    """Which direction of the estimate counts against p."""
    verdict: Verdict
    estimate: float
    """Seed mean of p minus seed mean of the baseline on the criterion's scale (NaN if a side has no seed)."""
    ci_low: float
    ci_high: float
    """Interval at level 1 - 2 alpha' (NaN when insufficient or not decidable); for a final return with a
    declared return bound, ci_low is the lower of the t bound and the ceiling guard's."""
    margin: float
    """Declared margin on the estimate's scale (NaN if it cannot be formed; the note says why)."""
    n_p: int
    n_baseline: int
    """Seeds with a value on each side."""
    sd_p: float
    sd_baseline: float
    """Across-seed SDs (ddof=1) of the per-seed values, before the resolution floor."""
    df: float
    """Degrees of freedom of the t quantile: Welch-Satterthwaite for equal seed counts, min(n) - 1 for
    unequal ones (inf when both sides are exact)."""
    values_p: tuple[int, int]
    values_baseline: tuple[int, int]
    """(fewest, most) values a seed had in the window, per side (0, 0 if none)."""
    seeds_needed: SeedsNeeded | None
    """Plug-in figure (the observed estimate taken as the truth), for inconclusive criteria only."""
    note: str = ""
    """Why a verdict is insufficient or not decidable, or what else the reader must know."""
    seeds_design: SeedsNeeded | None = None
    """Design figure (true difference 0, the observed SDs; with a return bound also the seeds at the bound
    that the ceiling guard needs), for inconclusive criteria only."""
    p_value: float = math.nan
    """One-sided p-value of "beyond the margin on the harmful side" (analysis.statistics.p_value_different)."""
    different_holm: bool = False
    """Shown different after Holm's correction over every decidable criterion at every p of the
    environment (the per-criterion ``different`` verdict is unadjusted)."""
    sd_floor: float = 0.0
    """The resolution floor each side's SD was raised to (on the criterion's scale)."""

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
        """For an inconclusive metric: the largest plug-in seeds needed over its inconclusive criteria
        (None if the metric is not inconclusive, or any of them cannot be settled within the cap)."""
        return self._largest("seeds_needed")

    @property
    def seeds_design(self) -> int | None:
        """As :attr:`seeds_needed`, from the design figures (true difference 0)."""
        return self._largest("seeds_design")

    def _largest(self, attr: str) -> int | None:
        needed = [getattr(c, attr) for c in self.criteria if c.verdict is Verdict.INCONCLUSIVE]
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
class MetricWalk:
    """One metric's own fixed-sequence walk down from p = 1."""

    metric: str
    p_star: float
    """Lowest p such that it and every larger tested p are equivalent on this metric (1.0 if the first
    p below 1 is not)."""
    stop_p: float | None
    stop_verdict: Verdict | None
    stop_criterion: str | None
    stop_reason: str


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
    """Largest tested p shown different on some criterion after Holm's correction over every decidable
    criterion at every p (family-wise error <= alpha'); None if none."""
    p_different_unadjusted: float | None
    """Largest tested p with an unadjusted ``different`` verdict on some metric; None if none."""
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
    per_metric: Mapping[str, MetricWalk]
    """Each stability metric's own walk: its lowest p such that it and every larger p are equivalent on it."""
    kl_estimate: str = DEFAULT_KL_ESTIMATE
    """The logged KL the ``kl`` criteria judged (KL_ESTIMATES)."""
    holm_family: int = 0
    """Number of tests in p_different's Holm family."""
    max_seeds: int | None = None
    """The plan's largest seeds per p (seeds-needed figures above it are flagged); None: not known."""
    paper_p_star: float = PAPER_P_STAR
    criterion_values: Mapping[tuple[str, str], Any] = field(default_factory=dict, compare=False, repr=False)
    """(metric, criterion name) -> (its analysis.criteria.CriterionSpec, {p: per-seed values, shape (n_p,)})
    for every criterion, baseline included: what :mod:`analysis.dose` fits across p."""
    settle: Mapping[tuple[str, str], Any] = field(default_factory=dict, compare=False, repr=False)
    """(metric, criterion name) -> (settleable at the plan's maximum, its design SeedsNeeded from the
    p = 1 seeds alone) for every decidable criterion (:mod:`analysis.settle`)."""
    seed_values: Mapping[tuple[str, str], Mapping[float, Mapping[int, float]]] = field(
        default_factory=dict, compare=False, repr=False)
    """(metric, criterion name) -> {p: {seed: its per-seed value}}: :attr:`criterion_values` by seed, on the
    scale judged (log of a critic_loss level and of every variability); what ``study.views`` logs."""
    p_star_settleable: float | None = None
    """The all-metric walk on the settleable criteria only (metrics without one left out); None when no
    plan maximum is declared (then every criterion counts as settleable and it equals p_star)."""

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
    kl_estimate: str = DEFAULT_KL_ESTIMATE
    spending: str = "even"
    """How alpha is spent over the looks (analysis.spending.SPENDINGS): ``even`` alpha / looks, ``obf``
    Lan-DeMets O'Brien-Fleming at ``look_fractions``."""
    look_fractions: tuple[float, ...] = ()
    """The information fraction of each look so far (``obf``; this analysis is the last)."""
    nominal_alpha: float | None = None
    """The one-sided level of this look under ``obf`` (None: the even split)."""

    @property
    def alpha_per_look(self) -> float:
        """The one-sided level of every test of this look: alpha / looks (even), or the O'Brien-Fleming
        nominal level of the last look (obf)."""
        return self.alpha / self.looks if self.nominal_alpha is None else self.nominal_alpha

    @property
    def ci_level(self) -> float:
        """Level of every interval: 1 - 2 alpha_per_look (two one-sided tests at alpha_per_look)."""
        return 1.0 - 2.0 * self.alpha_per_look
