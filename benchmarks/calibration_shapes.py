"""Calibration of every criterion type on the shapes real seeds take: ceilings, skew, heavy tails, ties,
constant series, unequal seed counts, families of tests and whole adaptive studies.

    python benchmarks/calibration_shapes.py [--studies N]

Every rate goes through the rule's own code: :func:`analysis.criteria.judge` with the
:class:`~analysis.criteria.CriterionSpec` the analysis builds for that criterion, Holm's correction from
:mod:`analysis.statistics` and the walk from :mod:`analysis.walk`. The "old" columns apply the rule before
this version (Welch df, no floors, no ceiling guard) to the same samples, and "never" a rule that never
decides (which meets every "at most alpha" bound: the positive controls are what it fails). tests/test_calibration_shapes.py
runs smaller versions of the same simulations and checks the bounds; docs/analysis.md has the tables.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from analysis.criteria import (  # noqa: E402
    SCALE_DIFFERENCE, SCALE_LOG_RATIO, SCALE_RATIO, Ceiling, CriterionSpec, judge, variability,
)
from analysis.margins import ENV_FACTS, Margins  # noqa: E402
from analysis.model import MIN_SEEDS, Harm, Verdict  # noqa: E402
from analysis.statistics import decide, holm  # noqa: E402

CARTPOLE = ENV_FACTS["CartPole-v1"]
CAP = 500.0
RESOLUTION = Margins().resolution
RETURN_MARGIN = 0.1 * (CAP - CARTPOLE.random_return)
"""The CartPole return margin with every baseline seed at the cap: 0.1 x (500 - 23.68) = 47.6."""


def return_spec(margin: float = RETURN_MARGIN, ceiling: bool = True) -> CriterionSpec:
    """The final-return criterion as the analysis builds it for CartPole-v1 (ceiling guard on); the default
    margin is the analysis's with every baseline seed at the cap."""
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


def old_kl_verdict(x_p: np.ndarray, x_1: np.ndarray, margin: float, harm: Harm, alpha: float) -> Verdict:
    """The kl level rule before Fieller: the log ratio of per-seed levels, the seeds at or below 0
    dropped (no log), then :func:`old_verdict` on the logs."""
    a, b = np.log(x_p[x_p > 0]), np.log(x_1[x_1 > 0])
    if min(a.size, b.size) < MIN_SEEDS:
        return Verdict.INSUFFICIENT
    return old_verdict(a, b, margin, harm, alpha)


# -- the rules compared on the same samples ------------------------------------------------------------

Rule = Callable[[CriterionSpec, np.ndarray, np.ndarray, float], Verdict]
"""A verdict from (spec, per-seed values at p, at the baseline, one-sided alpha)."""


def new_rule(spec: CriterionSpec, x_p: np.ndarray, x_1: np.ndarray, alpha: float) -> Verdict:
    """The analysis's own verdict: :func:`analysis.criteria.judge` with the spec."""
    return judge(spec, x_p, x_1, alpha, plan=False).verdict


def never_decide(spec: CriterionSpec, x_p: np.ndarray, x_1: np.ndarray, alpha: float) -> Verdict:
    """A rule that never settles anything: it passes every "at most alpha" bound, so a calibration test
    that it passes proves nothing (the positive controls are there to fail it)."""
    return Verdict.INCONCLUSIVE


def replaced_rule(spec: CriterionSpec, x_p: np.ndarray, x_1: np.ndarray, alpha: float) -> Verdict:
    """The rule before this version on the same spec: Welch df at any counts, no SD floor, no ceiling
    guard, and for a ratio of means (kl) the log ratio without the seeds at or below 0."""
    if spec.scale == SCALE_RATIO:
        return old_kl_verdict(x_p, x_1, spec.margin, spec.harm, alpha)
    return old_verdict(x_p, x_1, spec.margin, spec.harm, alpha)


RULES: dict[str, Rule] = {"new": new_rule, "never": never_decide, "old": replaced_rule}
"""The three rules every calibration simulation applies to the same samples."""


@dataclass
class Rates:
    """Verdict rates of each rule over the same ``studies`` simulated samples."""

    studies: int
    counts: dict[str, dict[Verdict, int]]

    def rate(self, rule: str, verdict: Verdict = Verdict.EQUIVALENT) -> float:
        return self.counts[rule][verdict] / self.studies

    def eq(self, rule: str) -> float:
        return self.rate(rule, Verdict.EQUIVALENT)

    def diff(self, rule: str) -> float:
        return self.rate(rule, Verdict.DIFFERENT)

    def se(self, rule: str, verdict: Verdict = Verdict.EQUIVALENT) -> float:
        """Monte-Carlo SE of that rate."""
        r = self.rate(rule, verdict)
        return math.sqrt(r * (1.0 - r) / self.studies)


def tally(samples: Iterable[tuple[CriterionSpec, np.ndarray, np.ndarray]], alpha: float,
          rules: Mapping[str, Rule] = RULES) -> Rates:
    """Every rule's verdict on each (spec, x_p, x_1) sample, counted."""
    counts = {name: dict.fromkeys(Verdict, 0) for name in rules}
    studies = 0
    for spec, x_p, x_1 in samples:
        studies += 1
        for name, rule in rules.items():
            counts[name][rule(spec, x_p, x_1, alpha)] += 1
    return Rates(studies, counts)


# -- 1. ceilings: collapse mixtures at the margin ------------------------------------------------------

def collapse_rate(depth_to: float, margin: float = RETURN_MARGIN) -> float:
    """q such that seeds at the cap with probability 1 - q and at ``depth_to`` otherwise lose ``margin``."""
    return margin / (CAP - depth_to)


def ceiling_rates(n_p: int, n_1: int, depth_to: float, drop_factor: float, alpha: float, studies: int,
                  seed: int, rules: Mapping[str, Rule] = RULES) -> Rates:
    """Every rule's verdicts with the baseline's seeds all at the cap and the seeds at p collapsing to
    ``depth_to`` with the probability that makes the mean drop drop_factor x the margin (0: none
    collapses, p is truly equal)."""
    rng = np.random.default_rng(seed)
    q = drop_factor * collapse_rate(depth_to)
    spec = return_spec()

    def samples() -> Iterator[tuple[CriterionSpec, np.ndarray, np.ndarray]]:
        for _ in range(studies):
            yield spec, np.where(rng.random(n_p) < q, depth_to, CAP), np.full(n_1, CAP)

    return tally(samples(), alpha, rules)


def below_cap_rates(n: int, mean: float, sd: float, alpha: float, studies: int, seed: int,
                    rules: Mapping[str, Rule] = RULES) -> Rates:
    """Every rule's verdicts for an equal p on CartPole with seeds well below the cap (normal, clipped
    at 500; with mean 400 and SD 30 no seed is at the cap): the guard then costs (almost) nothing. The
    margin is the analysis's, from the baseline's seed mean."""
    rng = np.random.default_rng(seed)

    def samples() -> Iterator[tuple[CriterionSpec, np.ndarray, np.ndarray]]:
        for _ in range(studies):
            x_p, x_1 = (np.minimum(rng.normal(mean, sd, n), CAP) for _ in range(2))
            margin = Margins().return_margin(float(np.mean(x_1)), CARTPOLE.random_return)
            yield return_spec(margin), x_p, x_1

    return tally(samples(), alpha, rules)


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


def level_spec(harm: Harm = Harm.BOTH, margin: float = 1.0) -> CriterionSpec:
    """A difference criterion as the analysis builds it: a two-sided level (harm BOTH) or the final
    return of an environment without a return bound (DECREASE); SD floor resolution x margin."""
    name = "level_tail" if harm is Harm.BOTH else "final_return"
    return CriterionSpec("entropy" if harm is Harm.BOTH else "eval_return", name, "tail" if harm is Harm.BOTH
                         else "final", SCALE_DIFFERENCE, harm, margin, RESOLUTION * margin)


def level_rates(n_p: int, n_1: int, shape: str, alpha: float, studies: int, seed: int,
                side: float = 1.0, harm: Harm = Harm.BOTH, sd: float = 1.0,
                rules: Mapping[str, Rule] = RULES) -> Rates:
    """Every rule's verdicts of a difference criterion (margin 1, seed SD ``sd`` on both sides, true
    difference ``side`` x the margin: at its edge for side +-1, truly equal for 0). harm BOTH: a
    two-sided level; DECREASE (with side -1): the final return without a bound, where a left-skewed
    small side is the liberal case."""
    rng = np.random.default_rng(seed)
    spec = level_spec(harm)

    def samples() -> Iterator[tuple[CriterionSpec, np.ndarray, np.ndarray]]:
        for _ in range(studies):
            yield spec, side + sd * draw(shape, rng, n_p), sd * draw(shape, rng, n_1)

    return tally(samples(), alpha, rules)


def update_noise(kind: str, rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """Update-to-update noise of a metric's series: ``normal`` white noise, or ``spiky`` (t with 3 df:
    now and then a large jump)."""
    if kind == "normal":
        return rng.standard_normal(size)
    return rng.standard_t(3, size) / math.sqrt(3.0)


def variability_rates(n_p: int, n_1: int, noise: str, alpha: float, studies: int, seed: int,
                      window: int = 40, factor: float | None = None,
                      rules: Mapping[str, Rule] = RULES) -> Rates:
    """Every rule's verdicts of a variability criterion: each seed's window of ``window`` update values,
    the noise SD at p ``factor`` x the baseline's (default 1.25, the margin's edge; 1: no change),
    per-seed SDs varying 20% between seeds."""
    rng = np.random.default_rng(seed)
    margin = math.log(Margins().variability)
    factor = Margins().variability if factor is None else factor
    spec = CriterionSpec("kl", "variability_tail", "tail", SCALE_LOG_RATIO, Harm.INCREASE, margin,
                         RESOLUTION * margin)

    def seeds(n: int, scale: float) -> np.ndarray:
        sd = scale * np.exp(0.2 * rng.standard_normal(n))[:, None]
        series = sd * update_noise(noise, rng, (n, window))
        return np.log([variability(s) for s in series])

    def samples() -> Iterator[tuple[CriterionSpec, np.ndarray, np.ndarray]]:
        for _ in range(studies):
            yield spec, seeds(n_p, factor), seeds(n_1, 1.0)

    return tally(samples(), alpha, rules)


# -- 3. KL as a ratio of means, seeds at and below 0 ---------------------------------------------------

def kl_spec(baseline_level: float) -> CriterionSpec:
    """The kl level criterion as the analysis builds it: Fieller's ratio of means, margin log(1.5), SD
    floor resolution x (1.5 - 1) x the baseline's mean level (0 when that is not positive)."""
    margins = Margins()
    raw = (margins.kl - 1.0) * baseline_level if baseline_level > 0 else math.nan
    return CriterionSpec("kl", "level_tail", "tail", SCALE_RATIO, Harm.BOTH, math.log(margins.kl),
                         RESOLUTION * raw if math.isfinite(raw) else 0.0)


def kl_ratio_rates(n: int, alpha: float, studies: int, seed: int, ratio: float = 1.5, cv: float = 1.0,
                   rules: Mapping[str, Rule] = RULES) -> Rates:
    """Every rule's verdicts of the kl level criterion at a true ratio of means of ``ratio`` (1.5: the
    margin's edge), per-seed levels normal with an SD of ``cv`` x the baseline's mean (cv 1: seeds at
    or below 0 are common)."""
    rng = np.random.default_rng(seed)

    def samples() -> Iterator[tuple[CriterionSpec, np.ndarray, np.ndarray]]:
        for _ in range(studies):
            x_1 = 0.01 + 0.01 * cv * rng.standard_normal(n)
            x_p = 0.01 * ratio + 0.01 * cv * rng.standard_normal(n)
            yield kl_spec(float(np.mean(x_1))), x_p, x_1

    return tally(samples(), alpha, rules)


def kl_collapse_rates(n: int, alpha: float, studies: int, seed: int, share: float | None = None,
                      rules: Mapping[str, Rule] = RULES) -> Rates:
    """Every rule's verdicts of the kl level criterion when some seeds at p barely move their policy:
    each seed at p with probability ``share`` averages a KL estimate just below 0 (normal, mean -0.001,
    SD 0.0005), the others sit at the baseline's level (0.01, seed SD 20%). The default share puts
    the true ratio of means on the margin's edge, 1 / 1.5 (a false claim at any share above it). The
    rule before Fieller dropped those seeds (no log of a level <= 0) and saw only the healthy ones."""
    rng = np.random.default_rng(seed)
    low = -0.001
    share = (0.01 - 0.01 / Margins().kl) / (0.01 - low) if share is None else share

    def samples() -> Iterator[tuple[CriterionSpec, np.ndarray, np.ndarray]]:
        for _ in range(studies):
            x_1 = 0.01 * (1.0 + 0.2 * rng.standard_normal(n))
            x_p = np.where(rng.random(n) < share, low + 0.0005 * rng.standard_normal(n),
                           0.01 * (1.0 + 0.2 * rng.standard_normal(n)))
            yield kl_spec(float(np.mean(x_1))), x_p, x_1

    return tally(samples(), alpha, rules)


# -- 4. the family of "different" claims ---------------------------------------------------------------

def holm_family_rates(criteria: int, p_values: int, n: int, alpha: float, studies: int, seed: int,
                      shift: float = 0.9, shifted: int | None = None) -> dict[str, float]:
    """Rates of "some p shown different" ("holm", "raw": unadjusted, "never": a rule that never calls
    anything different) over the same studies of criteria x p_values two-sided level criteria (margin
    1, seed SD 1). ``shifted`` criteria (default all) sit at ``shift`` x the margin, the rest at 0:
    shift 0.9 is a family truly inside its margins, shift 3 with one shifted criterion a real drop."""
    rng = np.random.default_rng(seed)
    spec = CriterionSpec("entropy", "level_tail", "tail", SCALE_DIFFERENCE, Harm.BOTH, 1.0, RESOLUTION)
    total = criteria * p_values
    shifted = total if shifted is None else shifted
    hits = {"holm": 0, "raw": 0, "never": 0}
    for _ in range(studies):
        results = [judge(spec, (shift if i < shifted else 0.0) + rng.standard_normal(n), rng.standard_normal(n),
                         alpha, plan=False) for i in range(total)]
        hits["raw"] += any(r.verdict is Verdict.DIFFERENT for r in results)
        hits["holm"] += any(holm([r.p_value for r in results], alpha))
    return {k: v / studies for k, v in hits.items()}


# -- 5. a whole adaptive study on CartPole-like seeds ------------------------------------------------

def adaptive_study(grid: tuple[float, ...], pool: Mapping[float, np.ndarray], rule: Rule, initial: int = 5,
                   step: int = 5, most: int = 20, alpha: float = 0.05) -> float:
    """p* of one adaptive study judged on the final return alone by ``rule``: ``pool[p]`` holds the
    ``most`` seeds p would ever get, in order, so every rule sees the same seeds. Waves add ``step``
    seeds to the stop p and the baseline while the stop is inconclusive, as the runner does
    (analysis.walk.open_p), alpha split over the planned looks."""
    looks = 1 + math.ceil((most - initial) / step)
    spec = return_spec()
    count = dict.fromkeys(grid, initial)
    p_star = 1.0
    for _ in range(looks):
        p_star, stop, verdict = 1.0, None, None
        for p in grid[1:]:
            verdict = rule(spec, pool[p][:count[p]], pool[1.0][:count[1.0]], alpha / looks)
            if verdict is not Verdict.EQUIVALENT:
                stop = p
                break
            p_star = p
        if stop is None or verdict is not Verdict.INCONCLUSIVE:
            break
        for p in (1.0, stop):
            count[p] = min(most, count[p] + step)
    return p_star


def adaptive_rates(drop_factor: float, depth_to: float, studies: int, seed: int, initial: int = 5,
                   step: int = 5, most: int = 20, rules: Mapping[str, Rule] = RULES) -> dict[str, float]:
    """Rate, per rule over the same studies, of a p* that accepts p = 0.9, which loses drop_factor x
    the margin (every p below it loses more; drop_factor 0: no p loses anything, and accepting is
    right): seeds at the cap, or collapsed to ``depth_to``."""
    rng = np.random.default_rng(seed)
    q = collapse_rate(depth_to)
    grid = (1.0, 0.9, 0.8, 0.7)

    def collapse(p: float) -> float:
        return 0.0 if p == 1.0 else min(1.0, q * drop_factor * (1.0 + 2.0 * (0.9 - p) / 0.1))

    hits = dict.fromkeys(rules, 0)
    for _ in range(studies):
        pool = {p: np.where(rng.random(most) < collapse(p), depth_to, CAP) for p in grid}
        for name, rule in rules.items():
            hits[name] += adaptive_study(grid, pool, rule, initial, step, most) < 1.0
    return {k: v / studies for k, v in hits.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--studies", type=int, default=4000, help="simulated studies per cell (default 4000)")
    args = parser.parse_args(argv)
    n = args.studies
    a4 = 0.05 / 4
    print(f"# 1. Ceilings: baseline at 500, p's seeds collapse (to 262 or to 23.7) at the margin; alpha' = 0.05 and "
          f"{a4:g}; {n} studies per cell (never decide: 0 in every cell)")
    print("| seeds per side | collapse to | alpha' | drop / margin | new: equivalent | old: equivalent | new: different |")
    print("|---|---|---|---|---|---|---|")
    for alpha in (0.05, a4):
        for depth in (262.0, CARTPOLE.random_return):
            for k in (3, 5, 10, 20):
                for factor in (1.0, 1.5):
                    r = ceiling_rates(k, k, depth, factor, alpha, n, seed=k * 7 + int(depth))
                    print(f"| {k} | {depth:g} | {alpha:g} | {factor:g} | {r.eq('new'):.4f} | {r.eq('old'):.4f} | "
                          f"{r.diff('new'):.4f} |")
    print("\n# 1b. An equal p at the cap (every seed at 500): equivalent (new) at n seeds per side")
    print("| alpha' | " + " | ".join(str(k) for k in (20, 29, 30, 40, 43, 44)) + " |")
    for alpha in (0.05, a4, 0.05 / 3):
        rates = [ceiling_rates(k, k, 262.0, 0.0, alpha, 1, seed=0).eq("new") for k in (20, 29, 30, 40, 43, 44)]
        print(f"| {alpha:.4g} | " + " | ".join(f"{x:g}" for x in rates) + " |")
    print(f"\n# 2. Unequal counts and skew: false equivalent / alpha' at the margin's edge; {n} studies")
    print("| criterion | shape | seeds (p vs 1) | alpha' | new / alpha' | old / alpha' | new: accepted at no change |")
    print("|---|---|---|---|---|---|---|")
    for alpha in (a4, 0.05):
        for shape in SHAPES:
            for n_p, n_1 in ((5, 20), (10, 20), (5, 5)):
                power = level_rates(n_p, n_1, shape, alpha, n // 4, seed=n_p * 31 + n_1 + 1, side=0.0, sd=0.5,
                                    rules={"new": new_rule}).eq("new")
                for label, side, harm in (("level, upper edge", 1.0, Harm.BOTH), ("level, lower edge", -1.0, Harm.BOTH),
                                          ("return (one-sided)", -1.0, Harm.DECREASE)):
                    r = level_rates(n_p, n_1, shape, alpha, n, seed=n_p * 31 + n_1, side=side, harm=harm)
                    print(f"| {label} | {shape} | {n_p} vs {n_1} | {alpha:g} | {r.eq('new') / alpha:.2f} | "
                          f"{r.eq('old') / alpha:.2f} | {power:.3f} (level, SD 0.5) |")
        for noise in ("normal", "spiky"):
            for n_p, n_1 in ((5, 20), (10, 20), (5, 5)):
                r = variability_rates(n_p, n_1, noise, alpha, n // 2, seed=n_p * 37 + n_1)
                power = variability_rates(n_p, n_1, noise, alpha, n // 4, seed=n_p * 37 + n_1 + 1, factor=1.0,
                                          rules={"new": new_rule}).eq("new")
                print(f"| variability | {noise} update noise | {n_p} vs {n_1} | {alpha:g} | {r.eq('new') / alpha:.2f} | "
                      f"{r.eq('old') / alpha:.2f} | {power:.3f} |")
    print(f"\n# 3. kl as a ratio of means (Fieller), true ratio 1.5 (the edge), seed SD = mean; {n} studies; "
          "accepted: true ratio 1, seed SD half the mean")
    print("| seeds | new: false equivalent | old: false equivalent | new: accepted at ratio 1 | old: accepted |")
    print("|---|---|---|---|---|")
    for k in (5, 10, 20):
        r = kl_ratio_rates(k, 0.05, n, seed=k)
        ok = kl_ratio_rates(k, 0.05, n // 4, seed=k + 1, ratio=1.0, cv=0.5)
        print(f"| {k} | {r.eq('new'):.4f} | {r.eq('old'):.4f} | {ok.eq('new'):.4f} | {ok.eq('old'):.4f} |")
    print(f"\n# 3b. kl with a share of seeds at p just below 0 (the rest at the baseline's level), ratio of means "
          f"1 / 1.5 (the edge); {n} studies")
    print("| seeds | new: false equivalent | old: false equivalent |")
    print("|---|---|---|")
    for k in (5, 10, 20):
        r = kl_collapse_rates(k, 0.05, n, seed=k)
        print(f"| {k} | {r.eq('new'):.4f} | {r.eq('old'):.4f} |")
    print(f"\n# 4. Family of 'different' claims: 21 criteria x 5 p, 5 seeds; {n // 10} studies")
    null = holm_family_rates(21, 5, 5, 0.05, n // 10, seed=5)
    real = holm_family_rates(21, 5, 5, 0.05, n // 10, seed=6, shift=3.0, shifted=1)
    print(f"| all at 0.9 x the margin: some p shown different | Holm {null['holm']:.4f} | unadjusted {null['raw']:.4f} |")
    print(f"| one criterion 3 x the margin: shown different | Holm {real['holm']:.4f} | unadjusted {real['raw']:.4f} |")
    print(f"\n# 5. Whole adaptive studies, return criterion; {n // 4} studies (never decide: 0 in every row)")
    print("| plan | collapse to | drop at p = 0.9 / margin | new: p* <= 0.9 | old: p* <= 0.9 |")
    print("|---|---|---|---|---|")
    for label, plan in (("5 + 5 to 20 (4 looks)", (5, 5, 20)), ("10 + 20 to 50 (3 looks)", (10, 20, 50))):
        for depth in (262.0, CARTPOLE.random_return):
            for factor in (0.0, 0.25, 1.0, 2.0, 3.0):
                r = adaptive_rates(factor, depth, n // 4, seed=int(factor * 10 + depth), initial=plan[0],
                                   step=plan[1], most=plan[2])
                print(f"| {label} | {depth:g} | {factor:g} | {r['new']:.4f} | {r['old']:.4f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
