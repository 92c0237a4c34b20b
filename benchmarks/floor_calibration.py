"""False "equivalent" at the margin's edge on worlds resampled from a committed study's real p = 1 seeds.

For every decidable criterion of one committed study (results/<env>/archive, per-seed values built by the
analysis itself, :func:`benchmarks.dose_calibration.baseline_values`): whole p = 1 seeds are resampled
into two arms (``n_p`` vs ``n_1``), the p arm is moved to the margin's edge on the criterion's own scale
(harm-aware: down for a return, up for a variability, each edge of a two-sided level in turn; a ratio of
means scaled by exp(M)), and :func:`analysis.criteria.judge` with the analysis's own spec (SD floor,
ceiling guard, the noise floor already in the values) is asked for a verdict at one-sided alpha'. Every
"equivalent" is false: the true difference is exactly the margin.

``--old`` runs the rule this replaced (each side's SD only floored at resolution x M, a smaller side of tied
seeds included) on the same samples. The last column is the positive control: the same resampling with no
shift (a p that loses nothing), the rate of "equivalent" (true acceptances).

``--hidden`` reproduces a flawed world for comparison: the shift is applied to the raw variability before
the noise floor, so a seed whose value sits at the floor (tied at the criterion's minimum) keeps it. Its
true difference on the criterion's scale is then M x (share of seeds above the floor), inside the margin,
and "equivalent" is a correct answer there, not a false one (docs/analysis.md, "Real seeds at the margin's
edge").

    .venv/bin/python benchmarks/floor_calibration.py                    # every criterion, ~3 min on 2 cores
    .venv/bin/python benchmarks/floor_calibration.py --studies 20000 --criteria value_bias:variability_tail
    .venv/bin/python benchmarks/floor_calibration.py --hidden --criteria value_bias:variability_tail
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from analysis import statistics  # noqa: E402
from analysis.criteria import SCALE_RATIO, CriterionSpec, judge  # noqa: E402
from analysis.model import Harm, Verdict  # noqa: E402

ARMS: tuple[tuple[int, int], ...] = ((5, 20), (20, 20))
"""(seeds at p, seeds at p = 1) per cell: a 5-seed p against the 20 at p = 1, and 20 against 20."""


def edges(spec: CriterionSpec) -> tuple[int, ...]:
    """The harmful edges of a criterion: -1 (down by M), +1 (up by M), or both of a two-sided one."""
    return {Harm.DECREASE: (-1,), Harm.INCREASE: (1,), Harm.BOTH: (-1, 1)}[spec.harm]


def floor_ties(x: np.ndarray) -> np.ndarray:
    """Mask of the values tied at the sample's minimum when at least two are (a floor), else none."""
    at_min = np.isclose(x, x.min(), rtol=0.0, atol=1e-9)
    return at_min if at_min.sum() >= 2 else np.zeros(x.size, dtype=bool)


def shift(spec: CriterionSpec, x: np.ndarray, edge: int, keep: np.ndarray | None = None) -> np.ndarray:
    """x moved by ``edge`` x M on the criterion's scale (a ratio of means: scaled by exp(edge M)); the
    values flagged in ``keep`` stay where they are (the flawed floor-hidden world only)."""
    s = edge * spec.margin
    moved = x * math.exp(s) if spec.scale == SCALE_RATIO else x + s
    return moved if keep is None else np.where(keep, x, moved)


def false_equivalent(spec: CriterionSpec, base: np.ndarray, edge: int, n_p: int, n_1: int, alpha: float,
                     studies: int, rng: np.random.Generator, hidden: bool = False) -> tuple[float, float]:
    """(rate of "equivalent", true mean difference in margins) over ``studies`` resampled studies."""
    ties = floor_ties(base) if hidden else None
    hits = 0
    for _ in range(studies):
        i = rng.integers(0, base.size, n_p)
        a = shift(spec, base[i], edge, None if ties is None else ties[i])
        b = base[rng.integers(0, base.size, n_1)]
        hits += judge(spec, a, b, alpha, plan=False).verdict is Verdict.EQUIVALENT
    moved_share = 1.0 if ties is None else 1.0 - float(ties.mean())
    return hits / studies, edge * moved_share


@contextlib.contextmanager
def old_rule():  # type: ignore[no-untyped-def]
    """The rule before side_sds: each side's SD floored at the resolution alone, tied seeds included."""
    kept = statistics.side_sds
    statistics.side_sds = lambda x_p, x_1, floor: (statistics.floored_sd(x_p, floor),
                                                   statistics.floored_sd(x_1, floor))
    try:
        yield
    finally:
        statistics.side_sds = kept


def accepted(spec: CriterionSpec, base: np.ndarray, n_p: int, n_1: int, alpha: float, studies: int,
             rng: np.random.Generator) -> float:
    """Rate of "equivalent" when p loses nothing (both arms resampled from the same seeds, no shift)."""
    return sum(judge(spec, base[rng.integers(0, base.size, n_p)], base[rng.integers(0, base.size, n_1)],
                     alpha, plan=False).verdict is Verdict.EQUIVALENT for _ in range(studies)) / studies


def table(name: str, alpha: float, studies: int, seed: int, criteria: Sequence[str] | None,
          hidden: bool) -> list[tuple]:
    from benchmarks.dose_calibration import baseline_values

    rows = []
    for (metric, crit), (spec, base) in sorted(baseline_values(name).items()):
        if criteria and f"{metric}:{crit}" not in criteria:
            continue
        ties = int(floor_ties(base).sum())
        for edge in edges(spec):
            for n_p, n_1 in ARMS:
                rng = np.random.default_rng([seed, n_p, n_1, edge + 1, len(rows)])
                rate, truth = false_equivalent(spec, base, edge, n_p, n_1, alpha, studies, rng, hidden)
                control = accepted(spec, base, n_p, n_1, alpha, studies, rng) if edge == edges(spec)[0] \
                    else math.nan
                rows.append((metric, crit, edge, n_p, n_1, ties, base.size, truth, rate,
                             math.sqrt(rate * (1.0 - rate) / studies), control))
    return rows


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="cartpole", help="results/<env>/archive (default cartpole)")
    ap.add_argument("--alpha", type=float, default=0.0125, help="one-sided alpha' at a look (default 0.0125)")
    ap.add_argument("--studies", type=int, default=4000, help="studies per cell (default 4000)")
    ap.add_argument("--seed", type=int, default=30)
    ap.add_argument("--criteria", nargs="*", help="metric:criterion, e.g. value_bias:variability_tail")
    ap.add_argument("--old", action="store_true", help="the rule side_sds replaced, on the same samples")
    ap.add_argument("--hidden", action="store_true",
                    help="the flawed world: seeds at the floor keep their value (the shift hidden by the floor)")
    args = ap.parse_args(argv)
    if not (0.0 < args.alpha < 0.5) or args.studies < 1:
        ap.error("--alpha must lie in (0, 0.5) and --studies be >= 1")
    t0 = time.time()
    with old_rule() if args.old else contextlib.nullcontext():
        rows = table(args.env, args.alpha, args.studies, args.seed, args.criteria, args.hidden)
    print(f"{args.env}: alpha' {args.alpha:g}, {args.studies} studies per cell, "
          + ("the old rule" if args.old else "the current rule")
          + (", shift hidden by the floor (flawed world)" if args.hidden else ""))
    print("| metric | criterion | edge | seeds (p vs 1) | tied at the minimum | true difference / M | equivalent "
          "| / alpha' | accepted at no loss |")
    print("|---|---|---|---|---|---|---|---|---|")
    for metric, crit, edge, n_p, n_1, ties, n, truth, rate, se, control in rows:
        print(f"| {metric} | {crit} | {'+M' if edge > 0 else '-M'} | {n_p} vs {n_1} | {ties} of {n} "
              f"| {truth:+.2f} | {rate:.4f} +- {se:.4f} | {rate / args.alpha:.2f} | "
              + (f"{control:.3f} |" if math.isfinite(control) else "|"))
    print(f"({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
