"""What a plan can settle, from the p = 1 seeds alone, declared before any p < 1 is looked at.

A criterion whose baseline spread is so wide that showing equivalence would take more seeds than the
plan allows even if the true difference were 0 can never let the all-metric walk pass: today it keeps
p* at 1 whatever the other criteria show. Its design figure uses only the p = 1 seeds (their SD, floored
as the judgement floors it, taken for both sides; for a ratio of means the delta-method SD of the log
mean; for a capped return at least the seeds the ceiling guard needs with every seed at the cap), so
the choice cannot look at the answer it gates: a criterion is "not settleable at this margin with N
seeds" when that figure exceeds the plan's maximum N. It stays in the per-metric table; the all-metric
p* is given both ways, on the settleable criteria and on all.

Selecting criteria by the baseline alone cannot raise the false "equivalent" rate of a criterion: a
claim is only made on a selected one, so P(selected and claimed) <= P(claimed) <= alpha
(tests/test_settle.py measures it, with the positive control).
"""

from __future__ import annotations

import math

import numpy as np

from analysis.criteria import SCALE_RATIO, CriterionSpec
from analysis.model import MIN_SEEDS, SeedsNeeded
from analysis.statistics import ceiling_seeds, floored_sd, seeds_needed


def design_seeds(spec: CriterionSpec, x_1: np.ndarray, alpha: float) -> SeedsNeeded:
    """Seeds per side to show equivalence with the planned power if the true difference is 0, with the
    baseline's SD on both sides (None with its reason beyond the cap or without a figure)."""
    x = np.asarray(x_1, dtype=float)
    if spec.not_decidable or not (math.isfinite(spec.margin) and spec.margin > 0):
        return SeedsNeeded(None, spec.not_decidable or "no margin")
    if x.size < MIN_SEEDS:
        return SeedsNeeded(None, f"{x.size} baseline seed(s) with a value; a design figure needs >= {MIN_SEEDS}")
    sd = floored_sd(x, spec.sd_floor)
    if spec.scale == SCALE_RATIO:
        mean = float(np.mean(x))
        if mean <= 0:
            return SeedsNeeded(None, "the baseline mean is <= 0: no ratio to plan for")
        sd = sd / mean
    design = seeds_needed(0.0, spec.margin, sd, sd, spec.harm, alpha)
    if spec.ceiling is not None:
        at_cap = ceiling_seeds(spec.margin, spec.ceiling.width, alpha)
        if at_cap is None:
            return SeedsNeeded(None, "the ceiling guard needs more than the cap of seeds at the bound")
        if design.n is not None and design.n < at_cap:
            design = SeedsNeeded(at_cap, f"the ceiling guard: {at_cap} seeds at p, all at the bound")
    return design


def is_settleable(design: SeedsNeeded, max_seeds: int | None) -> bool:
    """Whether the plan's maximum covers the design figure (True when no maximum is declared)."""
    if max_seeds is None:
        return True
    return design.n is not None and design.n <= max_seeds


__all__ = ["design_seeds", "is_settleable"]
