"""Error rates of the final-return criterion on a capped environment without a preset (InvertedPendulum-v5).

    python -m benchmarks.return_caps [--studies 2000]

Baseline seeds all at the 1000 cap; seeds at p at the cap with probability 1 - q, else collapsed to the
random policy's return (5), q set so that the mean drop is ``drop`` x the return margin (0.1 x (1000 - 5)
= 99.5). One-sided alpha' 0.05. Each study is judged by ``analysis.criteria.judge`` with the spec the
analysis builds under four rules:

- ``inferred``: the range trainables.envs.return_cap infers (0 to 1000: 1000 steps x reward in [0, 1]);
- ``observed``: no range known; the cap the seeds show (analysis.criteria.observed_ceiling: every seed of
  a p at the best value), the most a collapse loses 1000 - 5;
- ``none``: the rule before (no guard for an environment outside the paper's table);
- ``never``: a rule that never decides (what the positive controls must tell apart).

With drop >= 1 "equivalent" is a false claim; with drop 0 it is right. The table is in docs/analysis.md
("Ceilings for any environment"); tests/test_return_caps.py runs a seeded small version.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from analysis.criteria import SCALE_DIFFERENCE, Ceiling, CriterionSpec, Sample, judge, observed_ceiling
from analysis.model import Harm, Verdict
from analysis.statistics import ceiling_seeds
from trainables.ppo.metrics import EVAL_RETURN

CAP = 1000.0
LOW = 0.0
RANDOM = 5.0
MARGIN = 0.1 * (CAP - RANDOM)
RESOLUTION = 0.1
RULES = ("inferred", "observed", "none", "never")


def width(rule: str) -> float:
    """The most one collapsed seed can lose under the rule (its ceiling's width)."""
    return CAP - LOW if rule == "inferred" else CAP - RANDOM


def _spec(rule: str, ceiling: Ceiling | None) -> CriterionSpec:
    return CriterionSpec(EVAL_RETURN, "final_return", "final", SCALE_DIFFERENCE, Harm.DECREASE, MARGIN,
                         RESOLUTION * MARGIN, ceiling)


def capped_studies(n: int, drop: float, rule: str, studies: int, seed: int, alpha: float) -> dict[str, float]:
    """Rates of each verdict over ``studies`` seeded studies of ``n`` seeds per side (module docstring)."""
    if rule not in RULES:
        raise ValueError(f"rule must be one of {', '.join(RULES)}, got {rule!r}")
    rng = np.random.default_rng(seed)
    q = drop * MARGIN / (CAP - RANDOM)
    counts = {v.value: 0 for v in Verdict}
    tolerance = RESOLUTION * MARGIN
    for _ in range(studies):
        x_1 = np.full(n, CAP)
        x_p = np.where(rng.random(n) < q, RANDOM, CAP)
        if rule == "never":
            counts[Verdict.INCONCLUSIVE.value] += 1
            continue
        if rule == "inferred":
            ceiling = Ceiling(CAP, CAP - LOW, tolerance)
        elif rule == "observed":
            ceiling, _ = observed_ceiling({1.0: Sample.of(x_1), 0.5: Sample.of(x_p)}, tolerance, RANDOM)
        else:
            ceiling = None
        counts[judge(_spec(rule, ceiling), x_p, x_1, alpha, plan=False).verdict.value] += 1
    return {k: v / studies for k, v in counts.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--studies", type=int, default=2000)
    parser.add_argument("--alpha", type=float, default=0.05)
    args = parser.parse_args(argv)
    print(f"# Capped return (InvertedPendulum-v5-like): baseline at {CAP:g}, collapses to {RANDOM:g}, margin "
          f"{MARGIN:g}, alpha' {args.alpha:g}, {args.studies} studies per cell")
    print("| seeds per side | drop / margin | " + " | ".join(f"{r}: equivalent" for r in RULES[:3])
          + " | inferred: different |")
    print("|---|---|---|---|---|---|")
    for n in (3, 5, 10, 20, 30):
        for drop in (1.0, 1.5):
            rates = {r: capped_studies(n, drop, r, args.studies, seed=n * 10 + int(drop * 10), alpha=args.alpha)
                     for r in RULES[:3]}
            print(f"| {n} | {drop:g} | " + " | ".join(f"{rates[r]['equivalent']:.4f}" for r in RULES[:3])
                  + f" | {rates['inferred']['different']:.4f} |")
    print()
    print("# Positive control: p equal to the baseline, every seed at the cap (one study: no randomness)")
    for rule in ("inferred", "observed"):
        first = ceiling_seeds(MARGIN, width(rule), args.alpha)
        shown = {k: capped_studies(k, 0.0, rule, 1, 0, args.alpha)["equivalent"] for k in (first - 1, first)}
        print(f"- {rule}: equivalent from {first} seeds per side (at {first - 1}: {shown[first - 1]:g}, at "
              f"{first}: {shown[first]:g}); never: {capped_studies(first, 0.0, 'never', 1, 0, args.alpha)['equivalent']:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
