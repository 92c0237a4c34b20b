"""The dose-response analysis: each criterion's effect modelled across p, with calibrated bounds.

The pairwise walk (:mod:`analysis.walk`) judges each p against p = 1 alone. Here the drop d = 1 - p is
the dose and the per-seed values of every tested p are the responses; the effect at d is the response's
mean at d minus its mean at d = 0 (p = 1), on the criterion's own scale and against its own margin and
harmful side (:class:`analysis.criteria.CriterionSpec`, as the pairwise rule judges them).

Method (docs/analysis.md, "Dose-response"):

- **Candidate shapes**, each mean(d) = e0 + b h(d; theta): ``linear`` h = d; ``power`` (convex) h = d^k,
  k in [1, 8]; ``emax`` (saturating) h = d / (ed50 + d); ``sigemax`` (sigmoid Emax, up to nearly a step)
  h = d^s / (ed50^s + d^s), s in {2, 4, 8, 16, 32}; ``hockey`` (no effect up to a change point c, then
  linear) h = max(0, d - c), c in [0, 0.95 max d]. The nonlinear parameters are profiled over a fixed
  grid, so every fit is a weighted least squares in (e0, b), closed form and vectorised.
- **Weights**: each p's own spread: the fit is on the p means with weights n_p / SD_p^2 (SD_p at least
  the criterion's resolution floor), i.e. the Gaussian likelihood with each p's own variance. A ratio of
  means (kl's level) is fitted on the log of each p's mean (weights n_p mean_p^2 / SD_p^2, the delta
  method), so its effect is the log ratio itself; a p whose mean is <= 0 leaves it without an estimate.
- **Combination**: model averaging by AIC weights (AIC = chi^2 + 2 x parameters), the averaged effect
  curve sum_m w_m g_m(d). **Lack of fit**: chi^2 of the best-AIC shape against chi^2(groups - parameters).
- **Bounds**: seed-level bootstrap within each p (whole seeds resampled within their p, each p's values
  first spread by sqrt(n / (n - 1)) about their mean so a resample's variance is not biased low), the
  whole fit (every shape, its profile and the AIC weights) repeated per resample; the bound at level
  alpha is the estimate minus/plus t_{1-alpha, df} times the bootstrap SD of the averaged effect, df the
  fewer seeds of the two tested p's nearest the dose minus 1 (a bootstrap-SE t bound: a plain percentile
  bound from 5-seed arms is liberal). Each bound starts from the least favourable plausible shape: the
  lower bound from the lowest of the averaged effect and every shape with AIC weight >= PLAUSIBLE (the
  upper from the highest), since a bias of the averaging itself (on a concave world power and the hockey
  stick both fall back to the line, and the average leans to the chord) is redone in every resample and
  so is not in the bootstrap SD. The plausible shapes include each shape at every value of its nonlinear
  parameter whose AIC is within PROFILE_DELTA of the best fit's (the profile guard): where noise lets a
  steeper power or a later change point win, the bootstrap, centred on that fit, repeats it, and the
  shallower fit the data do not rule out is where the bound starts. A capped return keeps the pairwise
  ceiling guard at each tested p, and where every baseline seed sits at the cap (no seed noise at d = 0
  to calibrate the shape's error against) each tested p's bounds are no tighter than its pairwise
  interval. The bootstrap SD is at
  least the SE the pairwise interval has at the criterion's SD floor (the fewer seeds of the two nearest
  tested p's against the baseline's): a spread below the floor is no evidence of precision.
- **Tolerated drop**: the tested d's in increasing order, a fixed sequence (each claim "the effect at d
  is inside the margin", at one-sided level alpha on the harmful side(s)): the tolerated drop is the
  largest d whose claim and every smaller d's claim hold, so the many d cost no extra error;
  p_model = 1 - it.
- **Crossing**: the smallest d on a fine grid of [0, max d] where the averaged fit reaches the margin's
  edge (none when it stays inside), with the bootstrap percentile interval (a resample that never
  crosses counts as crossing beyond max d: the interval's upper end is then null). Where every baseline
  seed sits at the cap, or the SD floor binds at a tested d, the interval is the bracket of the guarded
  bounds instead: from the tolerated drop to the smallest tested d shown beyond the margin (null: none is).
- **Different**: a fixed sequence from the largest d down, each p's bound beyond the margin on its
  harmful side, moving on only while the larger drop was shown different; p_different is the largest p
  reached.

Per metric the most restrictive criterion decides (the largest p_model); all-metric the most
restrictive metric. Criteria the pairwise rule calls not decidable (no margin, a window too short) are
not decidable here either.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from analysis.criteria import SCALE_RATIO, CriterionSpec, judge
from analysis.model import BASELINE_P, MIN_SEEDS, Harm, Verdict
from analysis.statistics import ceiling_excess, decide

MODELS: tuple[str, ...] = ("linear", "power", "emax", "sigemax", "hockey")
"""The candidate shapes (see the module docstring)."""

RESAMPLES = 400
"""Bootstrap resamples per criterion."""

PLAUSIBLE = 0.05
"""AIC weight from which a shape is plausible: each bound starts from the least favourable of the averaged
effect and every plausible shape's (docs/analysis.md, "Dose-response calibration")."""

PROFILE_DELTA = 3.84
"""AIC distance from the best fit within which a shape's nonlinear parameter value (k, ed50, change point)
is plausible too: each bound also starts from the least favourable of those. 3.84 is chi^2_1's 95%
quantile, so within one shape these are the values of its 95% profile-likelihood set; 2 left Acrobot-v1's
kl variability_learning on a concave world at 2.1 x alpha' (docs/analysis.md, "A shape's parameter the
data do not pin: the profile guard")."""

CURVE_POINTS = 101
"""Points of the fine dose grid the crossing and the figure's band use."""

_POWER_K = np.linspace(1.0, 8.0, 29)
_EMAX_ED50 = np.geomspace(0.01, 4.0, 30)
_HOCKEY_FRACTION = np.linspace(0.0, 0.95, 39)
_SIG_ED50, _SIG_HILL = (g.ravel() for g in np.meshgrid(np.linspace(0.02, 0.6, 30), np.array([2.0, 4.0, 8.0, 16.0, 32.0])))


class DoseError(ValueError):
    """Input the dose-response fit cannot take (no baseline, an unknown shape); the message says what."""


@dataclass(frozen=True)
class ModelFit:
    """One candidate shape's fit to the observed data."""

    name: str
    parameters: int
    theta: float
    """The profiled nonlinear parameter (k, ed50, change point; NaN for linear)."""
    e0: float
    slope: float
    chi2: float
    aic: float
    weight: float
    lack_of_fit_p: float
    """P(chi^2(groups - parameters) >= chi2); NaN without residual degrees of freedom."""


@dataclass(frozen=True)
class DoseResult:
    """One criterion's dose-response result (a not-decidable one has ``not_decidable`` set and NaNs)."""

    metric: str
    criterion: str
    harm: Harm
    margin: float
    scale: str
    alpha: float
    doses: tuple[float, ...]
    """The tested drops d = 1 - p (ascending, d = 0 left out)."""
    seeds: tuple[int, ...]
    """Seeds with a value at each tested d."""
    effect: tuple[float, ...]
    """The averaged fit's effect at each tested d."""
    low: tuple[float, ...]
    high: tuple[float, ...]
    """One-sided level-alpha bounds of the effect at each tested d (low with the ceiling guard)."""
    verdicts: tuple[Verdict, ...]
    """Each tested d's model-based verdict from (low, high) (:func:`analysis.statistics.decide`)."""
    tolerated_drop: float
    """Largest tested d of the fixed sequence up from d = 0 (0 when the smallest is not shown inside)."""
    crossing: float | None
    """Smallest d where the averaged fit reaches the margin's edge; None when it stays inside up to max d."""
    crossing_interval: tuple[float | None, float | None]
    """Bootstrap percentile interval (1 - 2 alpha) of the crossing; None above: beyond the tested range."""
    p_different: float | None
    """Largest p of the fixed sequence down from the lowest p shown beyond the margin; None: none."""
    models: tuple[ModelFit, ...]
    lack_of_fit_p: float
    """Of the best-AIC shape."""
    curve_d: tuple[float, ...] = ()
    curve_effect: tuple[float, ...] = ()
    curve_low: tuple[float, ...] = ()
    curve_high: tuple[float, ...] = ()
    """The averaged fit and its pointwise band on the fine grid (for the figure; not a simultaneous band)."""
    not_decidable: str = ""

    @property
    def p_model(self) -> float:
        """1 - the tolerated drop (1 when nothing below p = 1 is shown inside)."""
        return round(BASELINE_P - self.tolerated_drop, 12)

    @property
    def decidable(self) -> bool:
        return not self.not_decidable


# -- fitting --------------------------------------------------------------------------------------------

def _bases(name: str, d: np.ndarray, dmax: float) -> tuple[np.ndarray, np.ndarray]:
    """(theta grid (K,), basis h(d; theta) (K, len(d))) of one shape."""
    d = np.asarray(d, dtype=float)
    if name == "linear":
        return np.array([math.nan]), d[None, :]
    if name == "power":
        return _POWER_K, np.power(d[None, :], _POWER_K[:, None])
    if name == "emax":
        return _EMAX_ED50, d[None, :] / (_EMAX_ED50[:, None] + d[None, :])
    if name == "sigemax":
        dh = np.power(d[None, :], _SIG_HILL[:, None])
        return _SIG_ED50, dh / (np.power(_SIG_ED50[:, None], _SIG_HILL[:, None]) + dh)
    if name == "hockey":
        c = _HOCKEY_FRACTION * dmax
        return c, np.maximum(0.0, d[None, :] - c[:, None])
    raise DoseError(f"unknown dose-response shape {name!r}; known: {', '.join(MODELS)}")


def _wls(y: np.ndarray, w: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least squares of y ~ e0 + b h for every resample and grid value.

    y, w: (B, G); h: (K, G). Returns e0, b, chi2, each (B, K).
    """
    y3, w3, h3 = y[:, None, :], w[:, None, :], h[None, :, :]
    s0 = w3.sum(-1)
    wh = w3 * h3  # (B, K, G), shared by three sums: the products are evaluated as before, left to right
    s1 = wh.sum(-1)
    s2 = (wh * h3).sum(-1)
    t0 = (w3 * y3).sum(-1)
    t1 = (wh * y3).sum(-1)
    det = s0 * s2 - s1 * s1
    with np.errstate(divide="ignore", invalid="ignore"):
        b = np.where(det > 1e-300 * np.maximum(s0 * s2, 1e-300), (s0 * t1 - s1 * t0) / det, 0.0)
        e0 = (t0 - b * s1) / s0
    chi2 = (w3 * (y3 - e0[..., None] - b[..., None] * h3) ** 2).sum(-1)
    return e0, b, chi2


def _fit_all(y: np.ndarray, w: np.ndarray, d: np.ndarray, dmax: float, models: Sequence[str],
             grid: np.ndarray) -> dict[str, np.ndarray]:
    """Every shape's profiled fit for every resample: per shape (e0, b, theta, chi2) each (B,), and its
    mean effect on ``grid`` (B, len(grid)) as arrays in a dict keyed by shape name + field."""
    out: dict[str, np.ndarray] = {}
    rows = np.arange(y.shape[0])
    for name in models:
        theta, h = _bases(name, d, dmax)
        e0, b, chi2 = _wls(y, w, h)
        best = np.argmin(np.where(np.isfinite(chi2), chi2, np.inf), axis=1)
        _, hg = _bases(name, grid, dmax)  # (K, D); same theta grid as h
        out[name + ".e0"] = e0[rows, best]
        out[name + ".b"] = b[rows, best]
        out[name + ".chi2"] = chi2[rows, best]
        out[name + ".theta"] = theta[best]
        out[name + ".g"] = out[name + ".b"][:, None] * hg[best]  # effect (difference scale) on the grid
        # Every theta's fit too, for the profile guard (:func:`_plausible_profiles`).
        out[name + ".chi2_all"], out[name + ".b_all"], out[name + ".h_grid"] = chi2, b, hg
    return out


def _plausible_profiles(fits: Mapping[str, np.ndarray], models: Sequence[str], delta: float) -> np.ndarray:
    """The effect on the grid of every (shape, nonlinear parameter) of the observed fit (``_fit_all`` of one
    row) whose AIC is within ``delta`` of the best one's, (P, D)."""
    aics = {m: fits[m + ".chi2_all"][0] + 2.0 * _parameters(m) for m in models}
    best = min(float(np.nanmin(a)) for a in aics.values())
    rows = [(fits[m + ".b_all"][0][:, None] * fits[m + ".h_grid"])[np.isfinite(a) & (a <= best + delta)]
            for m, a in aics.items()]
    return np.concatenate(rows)


def _parameters(name: str) -> int:
    return {"linear": 2, "sigemax": 4}.get(name, 3)


def _average(fits: Mapping[str, np.ndarray], models: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """(AIC weights (B, M), averaged difference-scale effect on the grid (B, D))."""
    aic = np.stack([fits[m + ".chi2"] + 2.0 * _parameters(m) for m in models], axis=1)
    aic = np.where(np.isfinite(aic), aic, np.inf)
    rel = np.exp(-(aic - aic.min(axis=1, keepdims=True)) / 2.0)
    weights = rel / rel.sum(axis=1, keepdims=True)
    g = np.stack([fits[m + ".g"] for m in models], axis=1)  # (B, M, D)
    return weights, np.einsum("bm,bmd->bd", weights, g)


def _outside(effect: np.ndarray, margin: float, harm: Harm) -> np.ndarray:
    """Whether an effect has reached the margin's edge on the harmful side(s)."""
    if harm is Harm.DECREASE:
        return effect <= -margin
    if harm is Harm.INCREASE:
        return effect >= margin
    return np.abs(effect) >= margin


def _crossing(effect: np.ndarray, grid: np.ndarray, margin: float, harm: Harm) -> np.ndarray:
    """First grid d where the effect reaches the edge, per row of ``effect`` (B, D); inf: never."""
    hit = _outside(np.nan_to_num(effect, nan=0.0), margin, harm)
    first = np.argmax(hit, axis=1)
    return np.where(hit.any(axis=1), grid[first], np.inf)


# -- the fixed sequences ----------------------------------------------------------------------------------

def tolerated_drop(doses: Sequence[float], low: Sequence[float], high: Sequence[float], margin: float,
                   harm: Harm) -> float:
    """The largest tested d whose bounds, and every smaller d's, are inside the margin (a fixed sequence
    from the smallest d up); 0 when the smallest is not."""
    tolerated = 0.0
    for d, lo, hi in sorted(zip(doses, low, high)):
        if decide(lo, hi, margin, harm) is not Verdict.EQUIVALENT:
            break
        tolerated = d
    return tolerated


def different_from_lowest(doses: Sequence[float], low: Sequence[float], high: Sequence[float], margin: float,
                          harm: Harm) -> float | None:
    """The largest p = 1 - d of the fixed sequence from the largest d down, each shown beyond the margin
    (a non-rejection stops it); None when the largest d is not."""
    found = None
    for d, lo, hi in sorted(zip(doses, low, high), reverse=True):
        if decide(lo, hi, margin, harm) is not Verdict.DIFFERENT:
            break
        found = round(BASELINE_P - d, 12)
    return found


# -- one criterion ---------------------------------------------------------------------------------------

def _groups(values: Mapping[float, np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    p_all = sorted((p for p, x in values.items() if np.asarray(x).size >= MIN_SEEDS), reverse=True)
    d = np.array([round(BASELINE_P - p, 12) for p in p_all])
    xs = [np.asarray(values[p], dtype=float) for p in p_all]
    return d, xs


def _not_decidable(spec: CriterionSpec, alpha: float, why: str) -> DoseResult:
    return DoseResult(spec.metric, spec.name, spec.harm, spec.margin, spec.scale, alpha, (), (), (), (), (), (),
                      0.0, None, (None, None), None, (), math.nan, not_decidable=why)


def fit_criterion(spec: CriterionSpec, values: Mapping[float, np.ndarray], alpha: float,
                  models: Sequence[str] = MODELS, resamples: int = RESAMPLES, seed: int = 0,
                  guard: bool = True, tied_cap_guard: bool = True, floor_guard: bool = True,
                  profile_guard: bool = True) -> DoseResult:
    """The dose-response result of one criterion from its per-seed values per p ({p: shape (n_p,)}).

    ``alpha``: one-sided level of every bound; ``models``: the candidate set (a subset of MODELS);
    ``resamples``: bootstrap resamples; ``seed``: the bootstrap's generator seed (fixed: reproducible);
    ``guard``: start each bound from the least favourable plausible shape (the rule; False is the rule
    before it, from the average alone, liberal on concave worlds, kept for the calibration);
    ``tied_cap_guard``: where every baseline seed sits at a return cap, no bound tighter than the pairwise
    one at that p (the rule; False is the rule before it, liberal there, kept for the calibration);
    ``floor_guard``: the bootstrap SD of the effect no smaller than the SE the pairwise interval has at the
    criterion's SD floor (the rule; False: before it, liberal where the seeds' spread is below the floor,
    kept for the calibration); ``profile_guard``: the least favourable plausible shape taken over every
    shape's nonlinear parameter values within PROFILE_DELTA of the best AIC too (the rule; False: the
    shapes' best fits alone, liberal on noisy criteria, kept for the calibration).
    p's with fewer than MIN_SEEDS values are left out; the baseline p = 1 must have them.
    """
    if not 0.0 < alpha < 0.5:
        raise DoseError(f"alpha must be in (0, 0.5), got {alpha}")
    if not models or any(m not in MODELS for m in models):
        raise DoseError(f"models must be a non-empty subset of {', '.join(MODELS)}, got {tuple(models)!r}")
    if resamples < 50:
        raise DoseError(f"resamples must be >= 50 for a bootstrap SD, got {resamples}")
    if spec.not_decidable or not (math.isfinite(spec.margin) and spec.margin > 0):
        return _not_decidable(spec, alpha, spec.not_decidable or "no margin")
    d, xs = _groups(values)
    if d.size == 0 or d[0] != 0.0:
        return _not_decidable(spec, alpha, f"fewer than {MIN_SEEDS} baseline (p = 1) seeds with a value")
    if d.size < 3:
        return _not_decidable(spec, alpha, f"{d.size - 1} p below 1 with >= {MIN_SEEDS} seeds; a shape "
                                           "across p needs >= 2")
    dmax = float(d.max())
    grid = np.unique(np.concatenate([np.linspace(0.0, dmax, CURVE_POINTS), d]))
    at_dose = np.searchsorted(grid, d)
    n = np.array([x.size for x in xs], dtype=float)
    scale_size = max(1.0, *(float(np.max(np.abs(x))) for x in xs))
    floor = max(spec.sd_floor, 1e-9 * scale_size)

    ratio = spec.scale == SCALE_RATIO

    def rows_without_ratio(samples: list[np.ndarray]) -> np.ndarray:
        """Resamples with a p whose mean is <= 0 (no log ratio): their effects are NaN."""
        return np.stack([s.mean(axis=1) <= 0 for s in samples], axis=1).any(axis=1) if ratio \
            else np.zeros(samples[0].shape[0], dtype=bool)

    def stats_of(samples: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(means (B, G), weights (B, G)) of resampled groups (each (B, n_g))."""
        means = np.stack([s.mean(axis=1) for s in samples], axis=1)
        sds = np.stack([s.std(axis=1, ddof=1) for s in samples], axis=1)
        weights = n / np.maximum(sds, floor) ** 2
        if ratio:  # a ratio of means: fit the log of each p's mean, delta-method weights n mean^2 / SD^2
            positive = means > 0
            with np.errstate(divide="ignore", invalid="ignore"):
                logs = np.log(np.where(positive, means, 1.0))
            rows_ok = positive.all(axis=1)
            return (np.where(rows_ok[:, None], logs, 0.0),
                    np.where(rows_ok[:, None], weights * np.where(positive, means, 1.0) ** 2, 1.0))
        return means, weights

    # The observed fit.
    y0, w0 = stats_of([x[None, :] for x in xs])
    fits0 = _fit_all(y0, w0, d, dmax, models, grid)
    weights0, g0 = _average(fits0, models)
    effect0 = np.where(rows_without_ratio([x[None, :] for x in xs])[:, None], np.nan, g0)[0]

    # The seed-level bootstrap within each p, each p's values first spread by sqrt(n / (n - 1)).
    rng = np.random.default_rng(seed)
    boot = []
    for x in xs:
        spread = x.mean() + math.sqrt(x.size / (x.size - 1)) * (x - x.mean())
        boot.append(spread[rng.integers(0, x.size, size=(resamples, x.size))])
    yb, wb = stats_of(boot)
    fitsb = _fit_all(yb, wb, d, dmax, models, grid)
    weightsb, gb = _average(fitsb, models)
    effectb = np.where(rows_without_ratio(boot)[:, None], np.nan, gb)

    with np.errstate(invalid="ignore"):
        finite = np.where(np.isfinite(effectb), effectb, np.nan)
        sd = np.nanstd(finite, axis=0, ddof=1)
        bad = np.mean(~np.isfinite(effectb), axis=0) > alpha  # too many resamples without a ratio
    # df: the fewer seeds of the two tested p's nearest each grid point, - 1 (the 5-seed arms: 4, as Hsu's
    # rule gives the pairwise interval; the sum of the two - 2 was liberal on skewed returns).
    nearest = np.argsort(np.abs(grid[:, None] - d[None, :]), axis=1)[:, :2]
    df = np.maximum(n[nearest].min(axis=1) - 1.0, 1.0)
    floored = np.zeros(grid.size, dtype=bool)
    if floor_guard and spec.sd_floor > 0:
        # The resolution the pairwise interval keeps: each side's SD at least the criterion's SD floor.
        # The bootstrap resamples the seeds' own spread, which below the floor (every Hopper-v5 and
        # HalfCheetah-v5 seed's entropy variability on one value; Hopper-v5's value_bias at 0.012 margins)
        # is no evidence of precision: bounds of zero width there let a shape's fitting error through
        # (P(past) 1.00 and 0.26 on a concave world, 20 seeds). The SE at the floor, of the fewer seeds of
        # the two nearest tested p's against the baseline's, on the effect's scale:
        floor_se = spec.sd_floor * np.sqrt(1.0 / n[nearest].min(axis=1) + 1.0 / n[0])
        if ratio:
            m_1 = float(np.mean(xs[0]))
            floor_se = floor_se / m_1 if m_1 > 0 else np.zeros_like(floor_se)
        floored = floor_se > sd
        sd = np.maximum(sd, floor_se)
    # The bounds start from the least favourable plausible shape: the lowest (highest) of the average and
    # every shape holding at least PLAUSIBLE of the AIC weight, since a bias of the averaging itself is
    # redone in every resample and so is not in the bootstrap SD. The profile guard adds each shape at every
    # parameter value within PROFILE_DELTA of the best AIC: on a noisy criterion (Acrobot-v1's entropy
    # variability, 2.3 margins of seed SD) steep arms at 0.35 and 0.5 let a steeper power or a later change
    # point win, every such shape puts d = 0.3 near 0 where a cubic truth has 1 margin, and the bootstrap,
    # centred on that fit, repeats its choice (P(past) 0.055 at alpha' 0.0125 without the guard).
    low_from, high_from = effect0, effect0
    if guard:
        shapes0 = np.stack([fits0[m + ".g"][0] for m in models], axis=0)  # (M, D)
        plausible = shapes0[weights0[0] >= PLAUSIBLE]
        if profile_guard:
            plausible = np.concatenate([plausible, _plausible_profiles(fits0, models, PROFILE_DELTA)])
        if plausible.size:
            low_from = np.minimum(effect0, plausible.min(axis=0))
            high_from = np.maximum(effect0, plausible.max(axis=0))
    t = stats.t.ppf(1.0 - alpha, df)
    curve_low = np.where(bad, -np.inf, low_from - t * sd)
    curve_high = np.where(bad, np.inf, high_from + t * sd)

    doses, effect = d[1:], effect0[at_dose[1:]]
    low, high = curve_low[at_dose[1:]].copy(), curve_high[at_dose[1:]].copy()
    tied = False
    if spec.ceiling is not None:  # the pairwise guard: collapses the seeds at the cap may hide
        c = spec.ceiling
        for i, x in enumerate(xs[1:]):
            below = int(np.sum(x < c.bound - c.tolerance))
            low[i] = min(low[i], effect[i] - c.width * ceiling_excess(below, x.size, alpha))
        tied = tied_cap_guard and bool(np.all(xs[0] >= c.bound - c.tolerance))
        if tied:
            # Every baseline seed at the cap: the baseline has no seed noise, the bootstrap SD is the
            # resolution floor alone, and a shape outside the candidates (a concave drop) is fitted with an
            # error larger than t x that floor, so the bound would claim "inside" past the true tolerated
            # drop in every study (docs/analysis.md, "Dose-response calibration"). The model then claims
            # nothing the pairwise comparison at that p would not.
            for i, x in enumerate(xs[1:]):
                pairwise = judge(spec, x, xs[0], alpha, plan=False)
                low[i] = min(low[i], pairwise.ci_low)
                high[i] = max(high[i], pairwise.ci_high)
    verdicts = tuple(decide(lo, hi, spec.margin, spec.harm) for lo, hi in zip(low, high))
    crossing0 = float(_crossing(effect0[None, :], grid, spec.margin, spec.harm)[0])
    crossings = _crossing(effectb, grid, spec.margin, spec.harm)
    ranked = np.sort(crossings)  # inf (never crossing) sorts last
    c_low = ranked[int(math.floor(alpha * (resamples - 1)))]
    c_high = ranked[int(math.ceil((1.0 - alpha) * (resamples - 1)))]
    if tied or bool(floored[at_dose[1:]].any()):
        # The bootstrap's crossings have only the resolution floor's spread here, so their interval never
        # held the true crossing of a shape outside the candidates (CartPole-v1's return, convex, concave,
        # hockey@0.2 and step worlds: 0.00 at 5, 10 and 20 seeds), nor where the SD floor binds (their
        # spread is below the resolution). The bracket the guarded bounds give instead: past the tolerated
        # drop, and at or before the smallest d shown beyond the margin.
        c_low = tolerated_drop(doses, low, high, spec.margin, spec.harm)
        beyond = [x for x, v in zip(doses, verdicts) if v is Verdict.DIFFERENT]
        c_high = min(beyond) if beyond else math.inf

    fits = []
    groups = d.size
    for i, m in enumerate(models):
        k = _parameters(m)
        chi2 = float(fits0[m + ".chi2"][0])
        lof = float(stats.chi2.sf(chi2, groups - k)) if groups > k else math.nan
        fits.append(ModelFit(m, k, float(fits0[m + ".theta"][0]), float(fits0[m + ".e0"][0]),
                             float(fits0[m + ".b"][0]), chi2, chi2 + 2.0 * k, float(weights0[0, i]), lof))
    best = min(fits, key=lambda f: f.aic)

    def finite_or_none(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    return DoseResult(
        spec.metric, spec.name, spec.harm, spec.margin, spec.scale, alpha, tuple(float(x) for x in doses),
        tuple(int(x.size) for x in xs[1:]), tuple(float(x) for x in effect), tuple(float(x) for x in low),
        tuple(float(x) for x in high), verdicts, tolerated_drop(doses, low, high, spec.margin, spec.harm),
        finite_or_none(crossing0), (finite_or_none(float(c_low)), finite_or_none(float(c_high))),
        different_from_lowest(doses, low, high, spec.margin, spec.harm), tuple(fits), best.lack_of_fit_p,
        tuple(float(x) for x in grid), tuple(float(x) for x in effect0), tuple(float(x) for x in curve_low),
        tuple(float(x) for x in curve_high))


# -- per metric and environment --------------------------------------------------------------------------

@dataclass(frozen=True)
class MetricDose:
    """A metric's dose-response answer: its most restrictive decidable criterion."""

    metric: str
    p_model: float | None
    """The largest p_model of its decidable criteria (None: none decidable)."""
    criterion: str | None
    p_different: float | None
    """The largest model-based p_different of its criteria."""
    criteria: tuple[DoseResult, ...]


@dataclass(frozen=True)
class EnvDose:
    """An environment's dose-response answer."""

    env_id: str
    alpha: float
    p_model: float | None
    """All-metric: the most restrictive metric's p_model (None: some metric has no decidable criterion)."""
    metric: str | None
    per_metric: Mapping[str, MetricDose]


def metric_dose(metric: str, results: Sequence[DoseResult]) -> MetricDose:
    """The most restrictive decidable criterion of one metric."""
    decidable = [r for r in results if r.decidable]
    if not decidable:
        return MetricDose(metric, None, None, None, tuple(results))
    worst = max(decidable, key=lambda r: r.p_model)
    different = [r.p_different for r in decidable if r.p_different is not None]
    return MetricDose(metric, worst.p_model, worst.criterion, max(different, default=None), tuple(results))


def env_dose(env_id: str, criterion_values: Mapping[tuple[str, str], tuple[CriterionSpec, Mapping[float, np.ndarray]]],
             alpha: float, metrics: Sequence[str], models: Sequence[str] = MODELS,
             resamples: int = RESAMPLES) -> EnvDose:
    """Every criterion of ``criterion_values`` ((metric, criterion) -> (spec, {p: values}), as
    :attr:`analysis.model.EnvResult.criterion_values` holds them) fitted; per metric and all-metric."""
    per: dict[str, list[DoseResult]] = {m: [] for m in metrics}
    for i, ((metric, _), (spec, values)) in enumerate(sorted(criterion_values.items())):
        if metric in per:
            per[metric].append(fit_criterion(spec, values, alpha, models, resamples, seed=i))
    per_metric = {m: metric_dose(m, rs) for m, rs in per.items()}
    located = [md for md in per_metric.values() if md.p_model is not None]
    if len(located) < len(per_metric) or not located:
        return EnvDose(env_id, alpha, None, None, per_metric)
    worst = max(located, key=lambda md: md.p_model)  # type: ignore[arg-type,return-value]
    return EnvDose(env_id, alpha, worst.p_model, worst.metric, per_metric)


__all__ = ["MODELS", "RESAMPLES", "DoseError", "DoseResult", "EnvDose", "MetricDose", "ModelFit",
           "different_from_lowest", "env_dose", "fit_criterion", "metric_dose", "tolerated_drop"]


# -- summary.json and the report ------------------------------------------------------------------------

def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def at_dose(result: DoseResult, d: float) -> Verdict | None:
    """A criterion's model-based verdict at tested drop d (None: d not tested or not decidable)."""
    for dose, verdict in zip(result.doses, result.verdicts):
        if math.isclose(dose, d, abs_tol=1e-9):
            return verdict
    return None


def metric_at(md: MetricDose, d: float) -> Verdict | None:
    """A metric's model-based verdict at d: the most serious of its decidable criteria's (as the pairwise
    rule combines them)."""
    from analysis.model import combine
    found = [v for r in md.criteria if r.decidable for v in [at_dose(r, d)] if v is not None]
    return combine(found) if found else None


def settleable_p_model(ed: EnvDose, settle: Mapping[tuple[str, str], tuple[bool, object]]) -> float | None:
    """The all-metric p_model on the settleable criteria only (metrics without one left out)."""
    worst = None
    for m, md in ed.per_metric.items():
        kept = [r for r in md.criteria if r.decidable and settle.get((m, r.criterion), (False,))[0]]
        if kept:
            p = max(r.p_model for r in kept)
            worst = p if worst is None else max(worst, p)
    return worst


def criterion_dict(r: DoseResult, settle: tuple[bool, object] | None = None) -> dict:
    out = {"not_decidable": r.not_decidable or None, "tolerated_drop": r.tolerated_drop if r.decidable else None,
           "p_model": r.p_model if r.decidable else None, "crossing": _num(r.crossing),
           "crossing_interval": list(r.crossing_interval), "p_different": r.p_different,
           "lack_of_fit_p": _num(r.lack_of_fit_p),
           "models": {f.name: {"weight": _num(f.weight), "aic": _num(f.aic), "theta": _num(f.theta),
                               "lack_of_fit_p": _num(f.lack_of_fit_p)} for f in r.models},
           "doses": list(r.doses), "effect": [_num(x) for x in r.effect],
           "bounds": [[_num(lo), _num(hi)] for lo, hi in zip(r.low, r.high)],
           "verdicts": [v.value for v in r.verdicts]}
    if settle is not None:
        ok, design = settle
        out["settleable"] = ok
        out["design_seeds_baseline"] = getattr(design, "n", None)
    return out


def env_dict(ed: EnvDose, settle: Mapping[tuple[str, str], tuple[bool, object]]) -> dict:
    """summary.json's ``dose`` block of one environment."""
    return {
        "method": "AIC-averaged " + ", ".join(MODELS) + "; seed bootstrap within p, t bound on the bootstrap SD; "
                  "tolerated drop by a fixed sequence up from d = 0",
        "alpha": ed.alpha, "p_model": ed.p_model, "metric": ed.metric,
        "p_model_settleable": settleable_p_model(ed, settle),
        "per_metric": {m: {"p_model": md.p_model, "criterion": md.criterion, "p_different": md.p_different,
                           "criteria": {r.criterion: criterion_dict(r, settle.get((m, r.criterion)))
                                        for r in md.criteria}}
                       for m, md in ed.per_metric.items()},
    }
