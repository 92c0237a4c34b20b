"""The mechanism beside the answer, as numbers (never judged): what the report's mechanism tables show and
summary.json's ``mechanism`` section holds, computed once here.

- ``at_baseline``: at p = 1, each seed's tail value of the lag-k cosines of single-transition policy
  gradients, the random-pair cosine, both noise scales and the design effect, and from them B_simple / T
  and T / design effect (what a rollout of T transitions is worth in independent ones);
- ``per_p``: the same tail values per p for the KL estimate that is not judged, entropy_squashed and the
  main gradient diagnostics;
- ``arms``: each control arm's final return per p beside subsample's.

Every quantity is a :class:`Stat` over seeds: mean, t interval, seeds, and the seeds whose noise scale is
+inf (pooled signal <= 0: too large to measure), which the mean leaves out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from analysis.criteria import final_return, window_values
from analysis.model import BASELINE_P, EnvResult, RunKey, SeedRun
from analysis.statistics import mean_ci
from trainables.ppo.metrics import (
    ENTROPY_SQUASHED, GRAD_COSINE_LAGS, GRAD_COSINE_LEAVE_ONE_OUT, GRAD_COSINE_RANDOM_PAIRS, GRAD_DESIGN_EFFECT,
    GRAD_NOISE_SCALE, GRAD_NOISE_SCALE_BLOCKS, GRAD_NOISE_SIGNAL, GRAD_NOISE_SIGNAL_BLOCKS, GRAD_NOISE_TRACE,
    GRAD_NOISE_TRACE_BLOCKS, KL,
)

POOLED: dict[str, tuple[str, str]] = {
    GRAD_NOISE_SCALE: (GRAD_NOISE_TRACE, GRAD_NOISE_SIGNAL),
    GRAD_NOISE_SCALE_BLOCKS: (GRAD_NOISE_TRACE_BLOCKS, GRAD_NOISE_SIGNAL_BLOCKS),
    GRAD_DESIGN_EFFECT: (GRAD_NOISE_TRACE_BLOCKS, GRAD_NOISE_TRACE),
}
"""Ratio quantities aggregated over a seed's tail updates as a ratio of means (numerator, denominator): an
update whose own estimate is undefined (signal <= 0) still counts, where a mean or median of the logged
ratio would drop it and bias the answer."""

LAG_METRICS: tuple[str, ...] = (*GRAD_COSINE_LAGS, GRAD_COSINE_RANDOM_PAIRS)
SCALE_METRICS: tuple[str, ...] = (GRAD_NOISE_SCALE, GRAD_NOISE_SCALE_BLOCKS, GRAD_DESIGN_EFFECT)
B_OVER_T = "b_simple_over_T"
T_OVER_DEFF = "T_over_design_effect"
PER_P_METRICS: tuple[str, ...] = (KL, ENTROPY_SQUASHED, GRAD_NOISE_SCALE, GRAD_NOISE_SCALE_BLOCKS,
                                  GRAD_DESIGN_EFFECT, GRAD_COSINE_LAGS[0], GRAD_COSINE_RANDOM_PAIRS,
                                  GRAD_COSINE_LEAVE_ONE_OUT)
"""The mechanism columns of the per-p table (those logged)."""


@dataclass(frozen=True)
class Stat:
    """A quantity over seeds: the mean and t interval of its finite values, the seeds it has, and how
    many of them are +inf."""

    mean: float
    low: float
    high: float
    seeds: int
    infinite: int = 0

    @classmethod
    def of(cls, values: Sequence[float], level: float) -> Stat:
        mean, low, high = mean_ci([v for v in values if v != math.inf], level)
        return cls(mean, low, high, sum(1 for v in values if not math.isnan(v)),
                   sum(1 for v in values if v == math.inf))

    def to_dict(self) -> dict[str, Any]:
        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None
        return {"mean": num(self.mean), "ci": [num(self.low), num(self.high)], "seeds": self.seeds,
                "infinite": self.infinite}


def _tail_level(run: SeedRun, metric: str, env: EnvResult) -> float:
    """The seed's mean of ``metric`` over the tail window (NaN without values)."""
    history = run.histories.get(metric)
    tail = env.windows.get("tail")
    if history is None or tail is None:
        return math.nan
    values = window_values(history, tail)
    return float(np.mean(values)) if values.size else math.nan


def seed_mechanism(run: SeedRun, metric: str, env: EnvResult) -> float:
    """One seed's tail value of a mechanism metric: the ratio of tail means for POOLED quantities (+inf
    when the pooled signal is <= 0), else the tail mean."""
    if metric in POOLED and all(m in run.histories for m in POOLED[metric]):
        top, bottom = (_tail_level(run, m, env) for m in POOLED[metric])
        if not (math.isfinite(top) and math.isfinite(bottom)):
            return math.nan
        return top / bottom if bottom > 0 else math.inf
    return _tail_level(run, metric, env)


def _logged(metric: str, runs: Sequence[SeedRun]) -> bool:
    return any(metric in r.histories or (metric in POOLED and all(x in r.histories for x in POOLED[metric]))
               for r in runs)


@dataclass(frozen=True)
class Mechanism:
    """One environment's mechanism numbers (module docstring); each mapping holds only what was logged."""

    at_baseline: dict[str, Stat]
    """Lag cosines, random pairs, noise scales, design effect, B_simple / T, T / design effect at p = 1."""
    rollout_steps: float | None
    """T, the transitions per rollout (None: not recorded, so no ratios to T)."""
    per_p: dict[float, dict[str, Stat]]
    """p -> PER_P_METRICS logged (the KL estimate that is judged left out)."""
    arms: dict[float, dict[str, Stat]]
    """p -> {"subsample" or a control arm: its final return}, for p = 1 and the p where a control arm ran."""

    def to_dict(self) -> dict[str, Any]:
        return {"rollout_steps": self.rollout_steps,
                "at_p1": {k: v.to_dict() for k, v in self.at_baseline.items()},
                "per_p": {f"{p:g}": {k: v.to_dict() for k, v in row.items()} for p, row in self.per_p.items()},
                "arms": {f"{p:g}": {k: v.to_dict() for k, v in row.items()} for p, row in self.arms.items()}}


def mechanism(env: EnvResult, runs: Mapping[RunKey, SeedRun], arms: Mapping[str, Mapping[RunKey, SeedRun]],
              rollout_steps: float | None, level: float) -> Mechanism:
    """The mechanism numbers of one environment's runs (the compared arm's ``runs`` and the control
    ``arms``, all of that environment)."""
    base = [r for k, r in runs.items() if k.p == BASELINE_P]
    at: dict[str, Stat] = {}
    for m in (*LAG_METRICS, *SCALE_METRICS):
        if _logged(m, base):
            at[m] = Stat.of([seed_mechanism(r, m, env) for r in base], level)
    if rollout_steps:
        if GRAD_NOISE_SCALE in at:
            at[B_OVER_T] = Stat.of([seed_mechanism(r, GRAD_NOISE_SCALE, env) / rollout_steps for r in base], level)
        if GRAD_DESIGN_EFFECT in at:
            values = [seed_mechanism(r, GRAD_DESIGN_EFFECT, env) for r in base]
            at[T_OVER_DEFF] = Stat.of([rollout_steps / v for v in values if v > 0], level)
    ps = sorted({k.p for k in runs}, reverse=True)
    present = [m for m in PER_P_METRICS if m != env.kl_estimate and _logged(m, list(runs.values()))]
    per_p = {p: {m: Stat.of([seed_mechanism(r, m, env) for k, r in runs.items() if k.p == p], level)
                 for m in present} for p in ps} if present else {}
    arm_table: dict[float, dict[str, Stat]] = {}
    final = env.windows.get("final")
    if arms and final is not None:
        arm_ps = {k.p for group in arms.values() for k in group} | ({BASELINE_P} if base else set())
        for p in sorted(arm_ps, reverse=True):
            row = {}
            for name, group in (("subsample", runs), *arms.items()):
                values = [final_return(r, final, env.facts.random_return)[0] for k, r in group.items() if k.p == p]
                if values:
                    row[name] = Stat.of(values, level)
            arm_table[p] = row
    return Mechanism(at, rollout_steps, per_p, arm_table)
