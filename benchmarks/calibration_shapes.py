"""Calibration of every criterion type on the shapes real seeds take: ceilings, skew, heavy tails, ties,
constant series, unequal seed counts, families of tests and whole adaptive studies.

    python benchmarks/calibration_shapes.py [--studies N]

Every rate goes through the rule's own code: :func:`analysis.criteria.judge` with the
:class:`~analysis.criteria.CriterionSpec` the analysis builds for that criterion, Holm's correction from
:mod:`analysis.statistics` and the walk from :mod:`analysis.walk`. The "old" columns apply the rule before
this version (Welch df, no floors, no ceiling guard) to the same samples. tests/test_calibration_shapes.py
runs smaller versions of the same simulations and checks the bounds; docs/analysis.md has the tables.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from analysis.criteria import (  # noqa: E402
    SCALE_DIFFERENCE, SCALE_LOG_RATIO, SCALE_RATIO, Ceiling, CriterionSpec, judge, variability,
)
from analysis.margins import ENV_FACTS, Margins  # noqa: E402
from analysis.model import Harm, Verdict  # noqa: E402
from analysis.statistics import decide, holm  # noqa: E402

CARTPOLE = ENV_FACTS["CartPole-v1"]
CAP = 500.0
RESOLUTION = Margins().resolution
RETURN_MARGIN = 0.1 * (CAP - CARTPOLE.random_return)
"""The CartPole return margin with every baseline seed at the cap: 0.1 x (500 - 23.68) = 47.6."""


def return_spec(margin: float = RETURN_MARGIN, ceiling: bool = True) -> CriterionSpec:
    """The final-return criterion as the analysis builds it for CartPole-v1 (ceiling guard on)."""
    low, high = CARTPOLE.return_range or (0.0, CAP)
    return CriterionSpec("eval_return", "final_return", "final", SCALE_DIFFERENCE, Harm.DECREASE, margin,
                         RESOLUTION * margin, Ceiling(high, high - low, RESOLUTION * margin) if ceiling else None)


def old_verdict(x_p: np.ndarray, x_1: np.ndarray, margin: float, harm: Harm, alpha: float) -> Verdict:
    """The rule before this version: Welch-Satterthwaite df at any counts, no SD floor, no ceiling guard."""
    from scipy import stats

    a, b = np.var(x_p, ddof=1) / x_p.size, np.var(x_1, ddof=1) / x_1.size
    d = float(np.mean(x_p) - np.mean(x_1))
    se = math.sqrt(a + b)
    if se == 0:
        return decide(d, d, margin, harm)
    df = (a + b) ** 2 / (a * a / (x_p.size - 1) + b * b / (x_1.size - 1))
    half = float(stats.t.ppf(1 - alpha, df)) * se
    return decide(d - half, d + half, margin, harm)


# -- 1. ceilings: collapse mixtures at the margin ------------------------------------------------------

def collapse_rate(depth_to: float, margin: float = RETURN_MARGIN) -> float:
    """q such that seeds at the cap with probability 1 - q and at ``depth_to`` otherwise lose ``margin``."""
    return margin / (CAP - depth_to)


def ceiling_rates(n_p: int, n_1: int, depth_to: float, drop_factor: float, alpha: float, studies: int,
                  seed: int) -> tuple[float, float, float]:
    """(new equivalent, old equivalent, new different) rates: baseline seeds all at the cap, seeds at p
    collapse to ``depth_to`` with the probability that makes the mean drop drop_factor x the margin."""
    rng = np.random.default_rng(seed)
    q = drop_factor * collapse_rate(depth_to)
    spec = return_spec()
    new_eq = old_eq = new_diff = 0
    for _ in range(studies):
        x_1 = np.full(n_1, CAP)
        x_p = np.where(rng.random(n_p) < q, depth_to, CAP)
        v = judge(spec, x_p, x_1, alpha, plan=False).verdict
        new_eq += v is Verdict.EQUIVALENT
        new_diff += v is Verdict.DIFFERENT
        old_eq += old_verdict(x_p, x_1, RETURN_MARGIN, Harm.DECREASE, alpha) is Verdict.EQUIVALENT
    return new_eq / studies, old_eq / studies, new_diff / studies


# -- 2. unequal counts and skew: level and variability criteria ----------------------------------------

def draw(shape: str, rng: np.random.Generator, n: int) -> np.ndarray:
    """Standardised seed noise (mean 0, SD 1) of a shape: normal, left-skewed lognormal (sigma 0.5),
    or Student t with 3 degrees of freedom."""
    if shape == "normal":
        return rng.standard_normal(n)
    if shape == "lognormal-left":
        s = 0.5
        z = np.exp(s * rng.standard_normal(n))
        return -(z - math.exp(s * s / 2)) / math.sqrt((math.exp(s * s) - 1) * math.exp(s * s))
    if shape == "t3":
        return rng.standard_t(3, n) / math.sqrt(3.0)
    raise ValueError(f"unknown shape {shape!r}; shapes are normal, lognormal-left, t3")


SHAPES = ("normal", "lognormal-left", "t3")


def level_rates(n_p: int, n_1: int, shape: str, alpha: float, studies: int, seed: int,
                side: float = 1.0, harm: Harm = Harm.BOTH) -> tuple[float, float]:
    """(new, old) false-equivalent rates of a difference criterion (margin 1, seed SD 1 on both sides,
    true difference ``side`` x the margin: at its edge). harm BOTH: a two-sided level; DECREASE (with
    side -1): the final return without a bound, where a left-skewed small side is the liberal case."""
    rng = np.random.default_rng(seed)
    name = "level_tail" if harm is Harm.BOTH else "final_return"
    spec = CriterionSpec("entropy", name, "tail", SCALE_DIFFERENCE, harm, 1.0, RESOLUTION * 1.0)
    new = old = 0
    for _ in range(studies):
        x_p, x_1 = side + draw(shape, rng, n_p), draw(shape, rng, n_1)
        new += judge(spec, x_p, x_1, alpha, plan=False).verdict is Verdict.EQUIVALENT
        old += old_verdict(x_p, x_1, 1.0, harm, alpha) is Verdict.EQUIVALENT
    return new / studies, old / studies


def update_noise(kind: str, rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """Update-to-update noise of a metric's series: ``normal`` white noise, or ``spiky`` (t with 3 df:
    now and then a large jump)."""
    if kind == "normal":
        return rng.standard_normal(size)
    return rng.standard_t(3, size) / math.sqrt(3.0)


def variability_rates(n_p: int, n_1: int, noise: str, alpha: float, studies: int, seed: int,
                      window: int = 40) -> tuple[float, float]:
    """(new, old) false-equivalent rates of a variability criterion: each seed's window of ``window``
    update values, the noise SD at p 1.25 x the baseline's (the margin's edge), per-seed SDs varying 20%
    between seeds."""
    rng = np.random.default_rng(seed)
    margin = math.log(Margins().variability)
    spec = CriterionSpec("kl", "variability_tail", "tail", SCALE_LOG_RATIO, Harm.INCREASE, margin,
                         RESOLUTION * margin)
    new = old = 0
    for _ in range(studies):
        def seeds(n: int, factor: float) -> np.ndarray:
            sd = factor * np.exp(0.2 * rng.standard_normal(n))[:, None]
            series = sd * update_noise(noise, rng, (n, window))
            return np.log([variability(s) for s in series])
        x_p, x_1 = seeds(n_p, Margins().variability), seeds(n_1, 1.0)
        new += judge(spec, x_p, x_1, alpha, plan=False).verdict is Verdict.EQUIVALENT
        old += old_verdict(x_p, x_1, margin, Harm.INCREASE, alpha) is Verdict.EQUIVALENT
    return new / studies, old / studies


# -- 3. KL as a ratio of means, seeds at and below 0 ---------------------------------------------------

def kl_ratio_rates(n: int, alpha: float, studies: int, seed: int, ratio: float = 1.5) -> float:
    """False-equivalent rate of the kl level criterion (Fieller) at a true ratio of means of ``ratio``
    (the margin's edge), per-seed levels with an SD as large as the mean, so seeds at or below 0 are
    common."""
    rng = np.random.default_rng(seed)
    margin = math.log(Margins().kl)
    spec = CriterionSpec("kl", "level_tail", "tail", SCALE_RATIO, Harm.BOTH, margin, 0.0)
    hits = 0
    for _ in range(studies):
        x_1 = 0.01 + 0.01 * rng.standard_normal(n)
        x_p = 0.01 * ratio + 0.01 * rng.standard_normal(n)
        hits += judge(spec, x_p, x_1, alpha, plan=False).verdict is Verdict.EQUIVALENT
    return hits / studies


# -- 4. the family of "different" claims ---------------------------------------------------------------

def holm_family_rates(criteria: int, p_values: int, n: int, alpha: float, studies: int,
                      seed: int) -> tuple[float, float]:
    """(Holm, unadjusted) rates of "some p shown different" when every criterion of every p sits at
    0.9 x its margin (truly inside it): criteria x p_values two-sided level criteria per study."""
    rng = np.random.default_rng(seed)
    spec = CriterionSpec("entropy", "level_tail", "tail", SCALE_DIFFERENCE, Harm.BOTH, 1.0, 0.0)
    holm_hits = raw_hits = 0
    for _ in range(studies):
        results = [judge(spec, 0.9 + rng.standard_normal(n), rng.standard_normal(n), alpha, plan=False)
                   for _ in range(criteria * p_values)]
        raw_hits += any(r.verdict is Verdict.DIFFERENT for r in results)
        holm_hits += any(holm([r.p_value for r in results], alpha))
    return holm_hits / studies, raw_hits / studies


# -- 5. a whole adaptive study on CartPole-like seeds ------------------------------------------------

def adaptive_study(grid: tuple[float, ...], collapse: Callable[[float], float], depth_to: float,
                   rng: np.random.Generator, initial: int = 5, step: int = 5, most: int = 20,
                   alpha: float = 0.05, ceiling: bool = True) -> float:
    """p* of one adaptive study judged on the final return alone, seeds drawn CartPole-like (at the cap,
    or collapsed to ``depth_to`` with probability collapse(p)); waves add ``step`` seeds to the stop p
    and the baseline while the stop is inconclusive, as the runner does (analysis.walk.open_p), alpha
    split over the planned looks."""
    looks = 1 + math.ceil((most - initial) / step)
    spec = return_spec(ceiling=ceiling)
    seeds = {p: list(np.where(rng.random(initial) < collapse(p), depth_to, CAP)) for p in grid}
    p_star = 1.0
    for _ in range(looks):
        p_star, stop, verdict = 1.0, None, None
        for p in grid[1:]:
            x_1 = np.asarray(seeds[1.0])
            if ceiling:
                verdict = judge(spec, np.asarray(seeds[p]), x_1, alpha / looks, plan=False).verdict
            else:
                verdict = old_verdict(np.asarray(seeds[p]), x_1, RETURN_MARGIN, Harm.DECREASE, alpha / looks)
            if verdict is not Verdict.EQUIVALENT:
                stop = p
                break
            p_star = p
        if stop is None or verdict is not Verdict.INCONCLUSIVE:
            break
        for p in (1.0, stop):
            if len(seeds[p]) < most:
                seeds[p] += list(np.where(rng.random(step) < collapse(p), depth_to, CAP))
    return p_star


def adaptive_rates(drop_factor: float, depth_to: float, studies: int, seed: int, ceiling: bool = True) -> float:
    """Rate of studies whose p* accepts p = 0.9 although it loses drop_factor x the margin (every p below
    it loses more): the family-wise rate of a false p*."""
    rng = np.random.default_rng(seed)
    q = collapse_rate(depth_to)
    grid = (1.0, 0.9, 0.8, 0.7)

    def collapse(p: float) -> float:
        return 0.0 if p == 1.0 else min(1.0, q * drop_factor * (1.0 + 2.0 * (0.9 - p) / 0.1))

    return sum(adaptive_study(grid, collapse, depth_to, rng, ceiling=ceiling) < 1.0
               for _ in range(studies)) / studies


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--studies", type=int, default=4000, help="simulated studies per cell (default 4000)")
    args = parser.parse_args(argv)
    n = args.studies
    a4 = 0.05 / 4
    print(f"# 1. Ceilings: baseline at 500, p's seeds collapse (to 262 or to 23.7) at the margin; alpha' = 0.05 and "
          f"{a4:g}; {n} studies per cell")
    print("| seeds per side | collapse to | alpha' | drop / margin | new: equivalent | old: equivalent | new: different |")
    print("|---|---|---|---|---|---|---|")
    for alpha in (0.05, a4):
        for depth in (262.0, CARTPOLE.random_return):
            for k in (3, 5, 10, 20):
                for factor in (1.0, 1.5):
                    new, old, diff = ceiling_rates(k, k, depth, factor, alpha, n, seed=k * 7 + int(depth))
                    print(f"| {k} | {depth:g} | {alpha:g} | {factor:g} | {new:.4f} | {old:.4f} | {diff:.4f} |")
    print(f"\n# 2. Unequal counts and skew: false equivalent / alpha' at the margin's edge; {n} studies")
    print("| criterion | shape | seeds (p vs 1) | alpha' | new / alpha' | old / alpha' |")
    print("|---|---|---|---|---|---|")
    for alpha in (a4, 0.05):
        for shape in SHAPES:
            for n_p, n_1 in ((5, 20), (10, 20), (5, 5)):
                for label, side, harm in (("level, upper edge", 1.0, Harm.BOTH), ("level, lower edge", -1.0, Harm.BOTH),
                                          ("return (one-sided)", -1.0, Harm.DECREASE)):
                    new, old = level_rates(n_p, n_1, shape, alpha, n, seed=n_p * 31 + n_1, side=side, harm=harm)
                    print(f"| {label} | {shape} | {n_p} vs {n_1} | {alpha:g} | {new / alpha:.2f} | {old / alpha:.2f} |")
        for noise in ("normal", "spiky"):
            for n_p, n_1 in ((5, 20), (10, 20), (5, 5)):
                new, old = variability_rates(n_p, n_1, noise, alpha, n // 2, seed=n_p * 37 + n_1)
                print(f"| variability | {noise} update noise | {n_p} vs {n_1} | {alpha:g} | {new / alpha:.2f} | "
                      f"{old / alpha:.2f} |")
    print(f"\n# 3. kl as a ratio of means (Fieller), true ratio 1.5 (the edge), seed SD = mean; {n} studies")
    for k in (5, 10, 20):
        print(f"| {k} seeds | false equivalent {kl_ratio_rates(k, 0.05, n, seed=k):.4f} (alpha 0.05) |")
    print(f"\n# 4. Family of 'different' claims: 21 criteria x 5 p at 0.9 x the margin, 5 seeds; {n // 10} studies")
    holm_rate, raw_rate = holm_family_rates(21, 5, 5, 0.05, n // 10, seed=5)
    print(f"| some p shown different | Holm {holm_rate:.4f} | unadjusted {raw_rate:.4f} |")
    print(f"\n# 5. Whole adaptive studies (5 + 5 per wave up to 20, 4 looks), return criterion; {n // 4} studies")
    print("| collapse to | drop at p = 0.9 / margin | new: false p* | old: false p* |")
    print("|---|---|---|---|")
    for depth in (262.0, CARTPOLE.random_return):
        for factor in (1.0, 2.0, 3.0):
            new = adaptive_rates(factor, depth, n // 4, seed=int(factor * 10 + depth))
            old = adaptive_rates(factor, depth, n // 4, seed=int(factor * 10 + depth), ceiling=False)
            print(f"| {depth:g} | {factor:g} | {new:.4f} | {old:.4f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
