"""Alpha spending over the looks of a growing seed set: the Lan-DeMets O'Brien-Fleming boundaries.

A study that adds seeds in waves and analyses after each one looks at its claims several times. The
even split (alpha / looks at every look) pays the same at the first look, with 5 seeds, as at the last,
with 20. Lan-DeMets spending with the O'Brien-Fleming-like function

    alpha(t) = 2 - 2 Phi(z_{1 - alpha / 2} / sqrt(t)),   t = information fraction (seeds / the plan's max)

spends almost nothing early and nearly all of alpha at t = 1. The nominal level of look k is 1 - Phi(c_k)
for the boundaries c_1 .. c_K of the one-sided group-sequential test with Corr(Z_i, Z_j) = sqrt(t_i / t_j)
(i <= j), solved one look at a time so that P(first crossing at look k) = alpha(t_k) - alpha(t_{k-1})
(recursive numerical integration, :func:`obf_boundaries`). The fractions are those of the looks that actually happened, so a
skipped wave or a changed plan gives other boundaries; a last look at t < 1 spends only alpha(t).
docs/analysis.md ("Spending over looks") has the calibration.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
from scipy import optimize, stats

SPENDINGS: tuple[str, ...] = ("even", "obf", "pocock")
"""``even``: alpha / looks at every look (Bonferroni); ``obf``: Lan-DeMets O'Brien-Fleming spending;
``pocock``: Lan-DeMets Pocock-like spending, alpha ln(1 + (e - 1) t) (more early, less at the last look)."""


class SpendingError(ValueError):
    """Information fractions or a level that spending cannot take; the message says what."""


def obf_spent(t: float, alpha: float) -> float:
    """Alpha spent by information fraction t in (0, 1] (0 at t = 0, alpha at t = 1)."""
    if t <= 0.0:
        return 0.0
    return float(2.0 - 2.0 * stats.norm.cdf(stats.norm.ppf(1.0 - alpha / 2.0) / math.sqrt(min(t, 1.0))))


def pocock_spent(t: float, alpha: float) -> float:
    """Alpha spent by information fraction t under the Pocock-like function alpha ln(1 + (e - 1) t)."""
    if t <= 0.0:
        return 0.0
    return float(alpha * math.log(1.0 + (math.e - 1.0) * min(t, 1.0)))


SPENT = {"obf": obf_spent, "pocock": pocock_spent}


def _check(fractions: Sequence[float], alpha: float) -> np.ndarray:
    t = np.asarray(fractions, dtype=float)
    if not 0.0 < alpha < 0.5:
        raise SpendingError(f"alpha must be in (0, 0.5), got {alpha}")
    if t.ndim != 1 or t.size == 0:
        raise SpendingError("need at least one look's information fraction")
    if not (np.all(np.isfinite(t)) and np.all(t > 0.0) and np.all(t <= 1.0 + 1e-12)):
        raise SpendingError(f"information fractions must lie in (0, 1], got {list(map(float, t))}")
    if np.any(np.diff(t) <= 0.0):
        raise SpendingError(f"information fractions must increase look by look, got {list(map(float, t))}")
    return np.minimum(t, 1.0)


_GRID = 2001
"""Points of the numerical integration over the not-yet-crossed sum (accuracy about 1e-7 in a level)."""
_SQRT_2PI = math.sqrt(2.0 * math.pi)


def _norm_pdf(z: np.ndarray) -> np.ndarray:
    """``scipy.stats.norm.pdf(z)`` to the bit (scipy's own formula), without its argument checks and
    support masks, which cost more than the formula on the 2001 x 2001 kernel of every look."""
    return np.exp(-z ** 2 / 2.0) / _SQRT_2PI


def obf_boundaries(fractions: Sequence[float], alpha: float, spending: str = "obf") -> tuple[float, ...]:
    """The one-sided z boundaries c_1 .. c_K (see :func:`_boundaries`), remembered per fractions, alpha and
    spending: an analysis asks for the same looks once per criterion and p, a record once per wave."""
    return _boundaries(tuple(float(f) for f in fractions), float(alpha), spending)


@functools.lru_cache(maxsize=256)
def _boundaries(fractions: tuple[float, ...], alpha: float, spending: str) -> tuple[float, ...]:
    """The one-sided z boundaries c_1 .. c_K of Lan-DeMets O'Brien-Fleming spending at ``fractions``.

    By the recursive integration of Armitage, McPherson and Rowe (1969): on the score scale
    S_k = Z_k sqrt(t_k) (a Brownian motion in t), the density of S_k on the paths that have not crossed is
    carried from look to look by the normal increment of variance t_k - t_{k-1}; each c_k solves
    P(first crossing at k) = alpha(t_k) - alpha(t_{k-1}) (deterministic, milliseconds). ``spending``
    picks alpha(t): ``obf`` (the default) or ``pocock``."""
    t = _check(fractions, alpha)
    spent = SPENT[spending]
    bounds: list[float] = []
    grid = weights = density = None
    for k in range(t.size):
        spend = spent(float(t[k]), alpha) - (spent(float(t[k - 1]), alpha) if k else 0.0)
        if k == 0:
            c = float(stats.norm.isf(spend)) if spend > 0 else math.inf
        else:
            sd = math.sqrt(t[k] - t[k - 1])

            def crossing(c: float) -> float:  # P(not crossed before k, S_k >= c sqrt(t_k)) - spend
                return float(np.sum(weights * density * stats.norm.sf((c * math.sqrt(t[k]) - grid) / sd))) - spend

            c = float(optimize.brentq(crossing, -4.0, 40.0, xtol=1e-9)) if spend > 0 else math.inf
        bounds.append(c)
        if k + 1 < t.size:  # the density of the paths not crossed at look k, on a grid below its boundary
            top = min(c, 40.0) * math.sqrt(t[k])
            new_grid = np.linspace(-10.0 * math.sqrt(t[-1]), top, _GRID)
            new_weights = np.full(_GRID, new_grid[1] - new_grid[0])
            new_weights[[0, -1]] /= 2.0
            if k == 0:
                density = _norm_pdf(new_grid / math.sqrt(t[0])) / math.sqrt(t[0])
            else:
                kernel = _norm_pdf((new_grid[:, None] - grid[None, :]) / sd) / sd
                density = kernel @ (weights * density)
            grid, weights = new_grid, new_weights
    return tuple(bounds)


def nominal_levels(fractions: Sequence[float], alpha: float, spending: str = "obf") -> tuple[float, ...]:
    """The one-sided nominal level of each look at ``fractions``: alpha / K for ``even``, 1 - Phi(c_k)
    for ``obf`` and ``pocock``."""
    if spending not in SPENDINGS:
        raise SpendingError(f"spending must be one of {', '.join(SPENDINGS)}, got {spending!r}")
    t = _check(fractions, alpha)
    if spending == "even":
        return tuple(alpha / t.size for _ in t)
    return tuple(float(stats.norm.sf(c)) for c in obf_boundaries(t, alpha, spending))


def look_fractions(seeds_per_look: Sequence[int], max_seeds: int) -> tuple[float, ...]:
    """Information fractions of looks with these seeds per p (the baseline's, per wave) under a plan of
    ``max_seeds``: seeds / max, the last capped at 1."""
    if max_seeds < 1 or any(n < 1 for n in seeds_per_look):
        raise SpendingError(f"seeds must be >= 1, got looks {list(seeds_per_look)} and max {max_seeds}")
    return tuple(min(n / max_seeds, 1.0) for n in seeds_per_look)


__all__ = ["SPENDINGS", "SpendingError", "look_fractions", "nominal_levels", "obf_boundaries", "obf_spent",
           "pocock_spent"]
