"""Per-seed reductions (a run to one number per criterion) and the judgement of one criterion.

Every criterion first reduces each seed's run to one number (final return, a window's level or
variability), and all inference is across seeds: :func:`judge` turns the two sides' per-seed values and
a :class:`CriterionSpec` (scale, harmful side, margin, resolution floor, return bound) into a
:class:`~analysis.model.CriterionResult`. The same function serves the analysis and the calibration
simulations (tests/test_calibration_*.py, benchmarks/threshold_calibration.py), so what is calibrated is
what is applied.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from analysis.model import (
    MIN_SEEDS, CriterionResult, Harm, History, SeedRun, SeedsNeeded, Span, Verdict,
)
from analysis.statistics import (
    ceiling_excess, ceiling_seeds, decide, difference_interval, floored_sd, p_value_different, ratio_interval,
    seeds_needed,
)
from records.names import STATUS_DIVERGED
from trainables.ppo.metrics import EVAL_RETURN

SCALE_DIFFERENCE = "difference"
SCALE_LOG_RATIO = "log ratio"
SCALE_RATIO = "ratio of means"
SCALES: tuple[str, ...] = (SCALE_DIFFERENCE, SCALE_LOG_RATIO, SCALE_RATIO)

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


# -- judging one criterion -------------------------------------------------------------------------------

def _range(counts: Sequence[int]) -> tuple[int, int]:
    return (min(counts), max(counts)) if counts else (0, 0)


@dataclass
class Sample:
    """Per-seed values of one criterion on one side (seed -> value), with the window counts behind them."""

    values: dict[int, float] = field(default_factory=dict)
    counts: list[int] = field(default_factory=list)

    @classmethod
    def of(cls, values: Sequence[float] | np.ndarray) -> Sample:
        """Values given as an array (seeds 0, 1, ...), without window counts."""
        return cls({i: float(v) for i, v in enumerate(values)})

    def array(self) -> np.ndarray:
        return np.array([self.values[s] for s in sorted(self.values)], dtype=float)


@dataclass(frozen=True)
class Ceiling:
    """A hard upper bound of the per-seed values that seeds reach (a capped return)."""

    bound: float
    """The bound (CartPole-v1: 500)."""
    width: float
    """bound - the lowest value allowed: the most one collapsed seed can lose."""
    tolerance: float
    """A seed within this of the bound counts as at the bound (resolution x margin)."""


def observed_ceiling(finals: Mapping[float, Sample], tolerance: float, floor: float,
                     min_seeds: int = 2) -> tuple[Ceiling | None, tuple[float, ...]]:
    """A return cap seen in the data, for an environment whose return range is not known: (the Ceiling
    to guard with, the p values, descending, whose every seed ends at the best value).

    A p is tied when it has at least ``min_seeds`` seeds with a final return and every one equals the
    best final return of any seed at any p (to rounding: a relative 1e-9). A capped return gives exactly
    that (every evaluation episode at the cap), a continuous one almost never, and seeds that cannot
    spread above a value are what the ceiling guard is for (docs/analysis.md, "Ceilings"): that best value
    is taken as the bound B, a seed within ``tolerance`` (resolution x the return margin) of it is at the
    bound, and the most a collapsed seed can lose is B - min(``floor``, the lowest final return seen),
    ``floor`` being the random policy's return (a collapse to random). (None, ()) when no p is tied.
    """
    values = [v for sample in finals.values() for v in sample.values.values() if math.isfinite(v)]
    if not values or not tolerance > 0:
        return None, ()
    best = max(values)
    tied = tuple(p for p in sorted(finals, reverse=True) if len(finals[p].values) >= min_seeds
                 and all(math.isclose(v, best, rel_tol=1e-9, abs_tol=1e-9) for v in finals[p].values.values()))
    width = best - min(floor, min(values))
    if not tied or not width > 0:
        return None, ()
    return Ceiling(best, width, tolerance), tied


@dataclass(frozen=True)
class CriterionSpec:
    """How one criterion is judged: everything but the per-seed values."""

    metric: str
    name: str
    """``final_return``, ``level_tail``, ``level_learning``, ``variability_tail``, ``variability_learning``."""
    window: str
    scale: str
    """One of SCALES: per-seed values compared as a difference of means (for log ratio: of logs), or,
    for ``ratio of means``, by Fieller's interval of mean(x_p) / mean(x_1) on the log scale."""
    harm: Harm
    margin: float
    """On the estimate's scale (log of the factor for the two ratio scales)."""
    sd_floor: float = 0.0
    """Each side's SD is at least this (in the per-seed values' own units)."""
    ceiling: Ceiling | None = None
    """A return bound: the lower end of the interval is also bounded by the ceiling guard."""
    not_decidable: str = ""
    """Why no number of seeds can settle it (non-empty: the verdict is NOT_DECIDABLE)."""
    note: str = ""
    """Anything else the reader must know (kept on the result)."""

    def __post_init__(self) -> None:
        if self.scale not in SCALES:
            raise ValueError(f"CriterionSpec.scale must be one of {', '.join(SCALES)}, got {self.scale!r}")


def judge(spec: CriterionSpec, x_p: Sample | np.ndarray, x_1: Sample | np.ndarray, alpha: float,
          plan: bool = True) -> CriterionResult:
    """The three-way verdict of one criterion from each side's per-seed values, at one-sided level alpha
    (the interval's level is 1 - 2 alpha). ``plan``: work out the seeds needed of an inconclusive verdict
    (the only costly part; simulations of verdict rates leave it out)."""
    s_p = x_p if isinstance(x_p, Sample) else Sample.of(x_p)
    s_1 = x_1 if isinstance(x_1, Sample) else Sample.of(x_1)
    a, b = s_p.array(), s_1.array()
    ratio = spec.scale == SCALE_RATIO
    sd_p = float(np.std(a, ddof=1)) if a.size >= 2 else math.nan
    sd_1 = float(np.std(b, ddof=1)) if b.size >= 2 else math.nan
    if not (a.size and b.size):
        estimate = math.nan
    elif ratio:
        m_p, m_1 = float(np.mean(a)), float(np.mean(b))
        estimate = math.log(m_p / m_1) if m_p > 0 and m_1 > 0 else math.nan
    else:
        estimate = float(np.mean(a) - np.mean(b))
    common = dict(metric=spec.metric, name=spec.name, window=spec.window, scale=spec.scale, harm=spec.harm,
                  estimate=estimate, margin=spec.margin, n_p=int(a.size), n_baseline=int(b.size), sd_p=sd_p,
                  sd_baseline=sd_1, values_p=_range(s_p.counts), values_baseline=_range(s_1.counts),
                  sd_floor=spec.sd_floor)
    if spec.not_decidable or not math.isfinite(spec.margin):
        why = spec.not_decidable or "no margin"
        return CriterionResult(**common, verdict=Verdict.NOT_DECIDABLE, ci_low=math.nan, ci_high=math.nan,
                               df=math.nan, seeds_needed=None, note="; ".join(filter(None, [why, spec.note])))
    if min(a.size, b.size) < MIN_SEEDS:
        why = (f"{a.size} seed(s) at p and {b.size} at the baseline with a value; a verdict needs "
               f">= {MIN_SEEDS} on each side")
        return CriterionResult(**common, verdict=Verdict.INSUFFICIENT, ci_low=math.nan, ci_high=math.nan,
                               df=math.nan, seeds_needed=None, note="; ".join(filter(None, [why, spec.note])))
    level = 1.0 - 2.0 * alpha
    interval = (ratio_interval if ratio else difference_interval)(a, b, level, spec.sd_floor)
    low, notes = interval.low, [spec.note] if spec.note else []
    if spec.ceiling is not None:
        c = spec.ceiling
        below = int(np.sum(a < c.bound - c.tolerance))
        excess = ceiling_excess(below, a.size, alpha)
        guard = estimate - c.width * excess
        if guard < low:
            notes.append(f"ceiling guard: {below} of {a.size} seeds at p below the bound {c.bound:g}; the "
                         f"rate of collapses they may hide is up to {excess:.3g} more, at most {c.width:g} each")
        low = min(low, guard)
    verdict = decide(low, interval.high, spec.margin, spec.harm)
    p_value = p_value_different(interval.estimate, interval.se, interval.df, spec.margin, spec.harm)
    needed = design = None
    if verdict is Verdict.INCONCLUSIVE and plan:
        # On the estimate's scale: for a ratio of means the delta-method SDs of the log of each mean.
        if ratio:
            m_p, m_1 = float(np.mean(a)), float(np.mean(b))
            e_p = floored_sd(a, spec.sd_floor) / m_p if m_p > 0 else math.nan
            e_1 = floored_sd(b, spec.sd_floor) / m_1 if m_1 > 0 else math.nan
        else:
            e_p, e_1 = floored_sd(a, spec.sd_floor), floored_sd(b, spec.sd_floor)
        if math.isfinite(e_p) and math.isfinite(e_1):
            needed = seeds_needed(estimate, spec.margin, e_p, e_1, spec.harm, alpha)
            design = seeds_needed(0.0, spec.margin, e_p, e_1, spec.harm, alpha)
            if spec.ceiling is not None:  # showing equivalence also needs the seeds the guard asks for
                design = _with_ceiling(design, spec.margin, spec.ceiling.width, alpha)
                if decide(estimate, estimate, spec.margin, spec.harm) is not Verdict.DIFFERENT:
                    needed = _with_ceiling(needed, spec.margin, spec.ceiling.width, alpha)
        else:
            needed = design = SeedsNeeded(None, "a mean at or below 0: no ratio to plan for")
    return CriterionResult(**common, verdict=verdict, ci_low=low, ci_high=interval.high, df=interval.df,
                           seeds_needed=needed, note="; ".join(notes), seeds_design=design, p_value=p_value)


def _with_ceiling(design: SeedsNeeded, margin: float, width: float, alpha: float) -> SeedsNeeded:
    """The design figure raised to the seeds the ceiling guard needs with every seed at the bound."""
    at_bound = ceiling_seeds(margin, width, alpha)
    if at_bound is None:
        return SeedsNeeded(None, f"the ceiling guard needs more than the cap of seeds at the bound (margin "
                                 f"{margin:.4g}, range {width:g})")
    if design.n is not None and design.n >= at_bound:
        return design
    return SeedsNeeded(at_bound, f"the ceiling guard: {at_bound} seeds at p, all at the bound, bound a "
                                 f"collapse rate x {width:g} below the margin {margin:.4g}")


def deciding(criteria: Sequence[CriterionResult], verdict: Verdict) -> CriterionResult:
    """The criterion behind a metric's verdict: of those with that verdict, the one reaching furthest
    into the harmful side (the first in order for insufficient and not decidable)."""
    same = [c for c in criteria if c.verdict is verdict]
    if verdict in (Verdict.INSUFFICIENT, Verdict.NOT_DECIDABLE):
        return same[0]
    return max(same, key=lambda c: c.badness if math.isfinite(c.badness) else -math.inf)
