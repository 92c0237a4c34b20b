"""Calibration of the dose-response analysis (analysis/dose.py) on worlds built from real p = 1 seeds.

A world: one criterion of one committed study (results/<env>/archive), its p = 1 per-seed values resampled
as whole seeds into every p of the committed grid (p = 1 and 0.9 with ``n_big`` seeds, the six others
with ``n_small``), plus an injected effect g(d) on the harmful side, in margins. Shapes: linear, convex,
concave, hockey sticks with the change point at three places, a step (no candidate shape has a jump) and
a flat world. The true tolerated drop is the largest tested d with |g| < 1 margin on all tested d up to
it. Per shape and seeds: how often the tolerated drop goes past the true one (the error, <= alpha), how
often the lowest p is shown different when it truly differs, and the located interval's width against
the pairwise walk's.

    .venv/bin/python benchmarks/dose_calibration.py                     # default table (~10 min, 2 cores)
    .venv/bin/python benchmarks/dose_calibration.py --studies 200 --envs hopper
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
import zlib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from analysis.criteria import SCALE_RATIO, CriterionSpec, judge  # noqa: E402
from analysis.dose import MODELS, DoseResult, fit_criterion, tolerated_drop  # noqa: E402
from analysis.model import BASELINE_P, Harm, Verdict  # noqa: E402

P_GRID: tuple[float, ...] = (1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5)
"""The committed studies' grid."""
DOSES = tuple(round(1.0 - p, 12) for p in P_GRID[1:])


def _hockey(c: float, at_half: float = 4.0) -> Callable[[np.ndarray], np.ndarray]:
    """Zero up to c, then linear, at_half margins at d = 0.5."""
    return lambda d: at_half * np.maximum(0.0, d - c) / (0.5 - c)


SHAPES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    # Each reaches exactly 1 margin at a tested d (a boundary null there), except flat.
    "flat": lambda d: 0.0 * d,
    "linear": lambda d: d / 0.25,                          # 1 M at d = 0.25
    "convex": lambda d: (d / 0.3) ** 3,                    # 1 M at 0.3
    "concave": lambda d: np.sqrt(d / 0.2),                 # 1 M at 0.2
    "hockey@0.1": lambda d: np.maximum(0.0, d - 0.1) / 0.1,    # 1 M at 0.2
    "hockey@0.2": lambda d: np.maximum(0.0, d - 0.2) / 0.05,   # 1 M at 0.25
    "hockey@0.3": lambda d: np.maximum(0.0, d - 0.3) / 0.05,   # 1 M at 0.35
    "step@0.25": lambda d: np.where(d >= 0.25 - 1e-9, 1.0, 0.0),  # a jump: outside the candidate set
}


def true_tolerated(shape: Callable[[np.ndarray], np.ndarray], doses: Sequence[float] = DOSES) -> float:
    """The largest tested d with |g| < 1 margin at it and every smaller tested d (0 if none)."""
    out = 0.0
    for d in sorted(doses):
        if abs(float(shape(np.array([d]))[0])) >= 1.0 - 1e-9:
            break
        out = d
    return out


def baseline_values(name: str) -> dict[tuple[str, str], tuple[CriterionSpec, np.ndarray]]:
    """(metric, criterion) -> (spec, p = 1 per-seed values) of a committed study's decidable criteria, from
    its archive (results/<name>/archive) through the analysis itself."""
    from analysis.loader import load_runs, source_settings
    from analysis.margins import env_facts
    from analysis.walk import analyse
    from records.archive import ArchiveRunSource

    source = ArchiveRunSource(ROOT / "results" / name / "archive")
    settings = source_settings(source)
    loaded = load_runs(source)
    envs = sorted({k.env_id for k in loaded.runs})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        analysis = analyse(loaded.runs, {e: env_facts(e) for e in envs}, settings.margins, settings.alpha,
                           settings.looks, kl_estimate=settings.kl_estimate, max_seeds=settings.max_seeds)
    env = analysis.envs[envs[0]]
    return {key: (spec, np.asarray(values[BASELINE_P], dtype=float))
            for key, (spec, values) in env.criterion_values.items()
            if not spec.not_decidable and math.isfinite(spec.margin) and BASELINE_P in values
            and np.asarray(values[BASELINE_P]).size >= 5}


def inject(spec: CriterionSpec, x: np.ndarray, effect_m: float) -> np.ndarray:
    """Values x moved by ``effect_m`` margins on the criterion's harmful side (up for a two-sided one)."""
    shift = effect_m * spec.margin * (-1.0 if spec.harm is Harm.DECREASE else 1.0)
    if spec.scale == SCALE_RATIO:
        return x * math.exp(shift)  # a ratio of means: every value scaled
    return x + shift


def draw_world(spec: CriterionSpec, base: np.ndarray, shape: Callable[[np.ndarray], np.ndarray],
               rng: np.random.Generator, n_big: int, n_small: int,
               p_grid: Sequence[float] = P_GRID) -> dict[float, np.ndarray]:
    """{p: values}: whole p = 1 seeds resampled into every p, the shape's effect injected."""
    out = {}
    for p in p_grid:
        n = n_big if p >= 0.9 else n_small
        x = base[rng.integers(0, base.size, n)]
        out[p] = inject(spec, x, float(shape(np.array([1.0 - p]))[0])) if p < 1.0 else x
    return out


def pairwise_tolerated(spec: CriterionSpec, world: Mapping[float, np.ndarray], alpha: float) -> float:
    """The pairwise walk's tolerated drop on one criterion: the fixed sequence down from p = 1 of
    :func:`analysis.criteria.judge` against p = 1 alone."""
    out = 0.0
    for p in sorted((p for p in world if p < 1.0), reverse=True):
        if judge(spec, world[p], world[1.0], alpha, plan=False).verdict is not Verdict.EQUIVALENT:
            break
        out = round(1.0 - p, 12)
    return out


def rates(spec: CriterionSpec, base: np.ndarray, shape: str, n_big: int, n_small: int, alpha: float,
          studies: int, seed: int, models: Sequence[str] = MODELS, resamples: int = 200,
          old: bool = False, before_profile: bool = False) -> dict[str, float]:
    """Per world: ``past`` P(tolerated drop > the true one) by the bound, ``past_point`` the same rule on
    the point estimate, ``pairwise_past`` the pairwise walk's; ``tolerated`` / ``pairwise`` the mean
    tolerated drops; ``different`` P(the lowest p shown different by the model); ``covered`` P(the crossing's interval
    holds the true crossing ``crossing``); with ``old``, ``past_old``: the rule before the plausible-shapes
    guard (``guard=False``: bounds from the averaged effect alone) on the same worlds and resamples; with
    ``before_profile``, ``past_before_profile``: the rule before the profile guard (``profile_guard=False``:
    each shape's best fit alone), the same way."""
    g = SHAPES[shape]
    truth = true_tolerated(g)
    rng = np.random.default_rng(seed)
    fine = np.linspace(0.0, max(DOSES), 2001)
    hit = np.nonzero(np.abs(g(fine)) >= 1.0 - 1e-9)[0]
    crossing = float(fine[hit[0]]) if hit.size else math.inf
    past = past_point = pair_past = diff = covered = past_old = past_before = 0
    tol_before = 0.0
    tol_sum = pair_sum = 0.0
    for i in range(studies):
        world = draw_world(spec, base, g, rng, n_big, n_small)
        r: DoseResult = fit_criterion(spec, world, alpha, models, resamples, seed=i)
        if old:
            past_old += fit_criterion(spec, world, alpha, models, resamples, seed=i,
                                      guard=False).tolerated_drop > truth + 1e-9
        if before_profile:
            rb = fit_criterion(spec, world, alpha, models, resamples, seed=i, profile_guard=False)
            past_before += rb.tolerated_drop > truth + 1e-9
            tol_before += rb.tolerated_drop
        past += r.tolerated_drop > truth + 1e-9
        past_point += tolerated_drop(r.doses, r.effect, r.effect, spec.margin, spec.harm) > truth + 1e-9
        pw = pairwise_tolerated(spec, world, alpha)
        pair_past += pw > truth + 1e-9
        tol_sum += r.tolerated_drop
        pair_sum += pw
        diff += r.p_different is not None
        lo, hi = r.crossing_interval
        covered += (lo is None or lo <= crossing + 1e-9) and (hi is None or crossing <= hi + 1e-9) \
            and not (lo is None and math.isfinite(crossing))
    return {"truth": truth, "past": past / studies, "past_point": past_point / studies,
            "pairwise_past": pair_past / studies, "tolerated": tol_sum / studies, "pairwise": pair_sum / studies,
            "different": diff / studies, "crossing": crossing, "covered": covered / studies,
            "past_old": past_old / studies if old else math.nan,
            "past_before_profile": past_before / studies if before_profile else math.nan,
            "tolerated_before_profile": tol_before / studies if before_profile else math.nan}


CASES: dict[str, tuple[tuple[str, str], ...]] = {
    "hopper": (("eval_return", "final_return"), ("entropy", "level_tail"), ("critic_loss", "level_tail")),
    "halfcheetah": (("entropy", "level_tail"), ("kl", "level_tail")),
    "cartpole": (("eval_return", "final_return"), ("critic_loss", "variability_tail")),
    "acrobot": (("explained_variance", "level_learning"), ("eval_return", "final_return"), ("entropy", "level_tail")),
    "lunarlander": (("value_bias", "level_learning"), ("eval_return", "final_return"), ("entropy", "level_tail")),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(CASES))
    parser.add_argument("--shapes", nargs="+", default=list(SHAPES))
    parser.add_argument("--seeds", nargs="+", type=int, default=[5, 10, 20], help="seeds per p below 0.9")
    parser.add_argument("--studies", type=int, default=400)
    parser.add_argument("--alpha", type=float, default=0.0125)
    parser.add_argument("--resamples", type=int, default=200)
    parser.add_argument("--criteria", nargs="+", default=None, help="only these, as metric:criterion")
    parser.add_argument("--other-criteria", action="store_true",
                        help="instead of the cases above, every other decidable criterion of each env")
    parser.add_argument("--old", action="store_true", help="also the rule before the plausible-shapes guard "
                        "(bounds from the average alone), on the same worlds (a last column)")
    parser.add_argument("--before-profile", action="store_true", help="also the rule before the profile guard "
                        "(each shape's best fit alone), on the same worlds (two last columns: P(past), mean "
                        "tolerated drop)")
    args = parser.parse_args(argv)
    print(f"alpha {args.alpha:g}, {args.studies} studies per cell (MC SE at alpha: "
          f"{math.sqrt(args.alpha * (1 - args.alpha) / args.studies):.4f}), {args.resamples} resamples")
    print("| env | criterion | shape | seeds (1, 0.9 / rest) | true tol. d | P(past), bound | P(past), point "
          "| P(past), pairwise | mean tol. d model / pairwise | P(lowest p different) | P(crossing covered) |"
          + (" P(past), average alone |" if args.old else "")
          + (" P(past), before the profile guard | mean tol. d, before |" if args.before_profile else ""))
    print("|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if args.old else "")
          + ("---|---|" if args.before_profile else ""))
    for name in args.envs:
        base = baseline_values(name)
        keys = [k for k in sorted(base) if k not in CASES[name]] if args.other_criteria else CASES[name]
        for key in keys:
            if args.criteria and f"{key[0]}:{key[1]}" not in args.criteria:
                continue
            spec, x = base[key]
            for shape in args.shapes:
                for n in args.seeds:
                    start = time.time()
                    r = rates(spec, x, shape, max(n, 20), n, args.alpha, args.studies, seed=zlib.crc32(f'{name}{key}{shape}{n}'.encode()),
                              resamples=args.resamples, old=args.old, before_profile=args.before_profile)
                    print(f"| {name} | {key[0]} {key[1]} | {shape} | {max(n, 20)} / {n} | {r['truth']:g} | "
                          f"{r['past']:.3f} | {r['past_point']:.3f} | {r['pairwise_past']:.3f} | "
                          f"{r['tolerated']:.3f} / {r['pairwise']:.3f} | {r['different']:.3f} | {r['covered']:.3f} |"
                          + (f" {r['past_old']:.3f} |" if args.old else "")
                          + (f" {r['past_before_profile']:.3f} | {r['tolerated_before_profile']:.3f} |"
                             if args.before_profile else "")
                          + f"  ({time.time() - start:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
