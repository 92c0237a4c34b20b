"""The seed schedule (analysis/schedule.py) against today's (analysis.walk.open_p) on real-shaped worlds.

A world: several criteria of one committed study (results/<env>/archive), its p = 1 seeds resampled as
whole seeds (every criterion of a drawn seed comes from the same real seed, so they keep their
correlation) into every p of the committed grid, and an effect of a given shape injected on the harmful
side of every criterion (in margins, :func:`benchmarks.dose_calibration.inject`). Each simulated study
runs the committed plan: 5 seeds at every p, then up to three waves of 5 (seed maximum 20, 4 looks),
alpha 0.05 spent by O'Brien-Fleming at the baseline's information fraction (as the stage spends it), and
the same total env steps for both schedules: ``--budget`` seed runs (default 70, what today's schedule
spends when it stays open), the new schedule's p per wave capped so its budget spreads over the looks
left. Both schedules draw their seeds from the same per-p pools, so they see the same seeds.

- **old**: today's, :func:`analysis.walk.open_p`: p = 1 and the stop p of the walk on all criteria;
- **new**: :func:`analysis.schedule.next_wave` (walk edge on the settleable criteria, model bound,
  settle list [0.75]).

After the last wave, per world: the located interval's width, model-based (p_model on the settleable
criteria minus the largest model-based p_different, 0 without one) and model-free (the settleable walk's
p* minus the largest p shown different by a fixed sequence per criterion from the lowest p up, the
criteria Bonferroni-split), P(0.75 decided) (every settleable criterion equivalent or different at 0.75,
pairwise), the seed runs spent, and P(past): how often the claimed threshold goes below the true one
(model-based / model-free), which the schedule must not raise. Monte-Carlo SEs beside each.

    nice -n 19 .venv/bin/python benchmarks/schedule_simulation.py                 # the docs table
    .venv/bin/python benchmarks/schedule_simulation.py --studies 20 --envs hopper  # quick
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from analysis.criteria import CriterionSpec, judge  # noqa: E402
from analysis.dose import fit_criterion  # noqa: E402
from analysis.model import BASELINE_P, Verdict  # noqa: E402
from analysis.schedule import CriterionState, Plan, next_wave, planned_level, walk_stop  # noqa: E402
from analysis.settle import design_seeds, is_settleable  # noqa: E402
from analysis.spending import nominal_levels  # noqa: E402
from benchmarks.dose_calibration import P_GRID, inject, true_tolerated  # noqa: E402

SHAPES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "flat": lambda d: 0.0 * d,                                          # no effect: truth p* = 0.5
    "linear": lambda d: d / 0.4,                                        # 1 M at p = 0.6
    "hockey@0.75": lambda d: np.maximum(0.0, d - 0.25) / 0.1,           # 0 down to 0.75, 1 M at 0.65
    "steep@0.9": lambda d: np.maximum(0.0, d - 0.1) / 0.1,              # 1 M at 0.8; 1.5 M at 0.75
}
"""Injected effects in margins on the harmful side; 0.75 is truly inside the margin in all but steep@0.9."""

CASES: dict[str, tuple[tuple[str, str], ...]] = {
    "hopper": (("eval_return", "final_return"), ("entropy", "level_tail"), ("critic_loss", "level_tail"),
               ("kl", "level_tail")),
    "halfcheetah": (("eval_return", "final_return"), ("entropy", "level_tail"), ("kl", "level_tail")),
    "cartpole": (("entropy", "level_tail"), ("kl", "level_tail"), ("critic_loss", "level_tail")),
}
"""The criteria of each world (those the committed answers turn on; Hopper-v5's critic_loss level_tail,
HalfCheetah-v5's return and CartPole-v1's tail critic_loss need more than 20 seeds: not settleable, the
last by far, so it holds today's all-criteria stop for good)."""

INITIAL, STEP, MAX_SEEDS = 5, 5, 20
LOOKS = 1 + (MAX_SEEDS - INITIAL) // STEP
ALPHA = 0.05
SETTLE_ALPHA = planned_level(LOOKS, ALPHA)
"""Settleability is judged at the plan's last look's level, as the stage judges it for scheduling."""


@dataclass
class World:
    """Per-criterion specs, the real p = 1 seeds (rows: seeds, columns: criteria) and the shape."""

    specs: tuple[CriterionSpec, ...]
    base: np.ndarray
    shape: Callable[[np.ndarray], np.ndarray]

    def pools(self, rng: np.random.Generator, p_grid: Sequence[float] = P_GRID) -> dict[float, np.ndarray]:
        """{p: (MAX_SEEDS, criteria)}: whole seeds drawn with replacement, the effect injected."""
        out = {}
        for p in p_grid:
            rows = self.base[rng.integers(0, self.base.shape[0], MAX_SEEDS)]
            if p < BASELINE_P:
                g = float(self.shape(np.array([1.0 - p]))[0])
                rows = np.column_stack([inject(s, rows[:, j], g) for j, s in enumerate(self.specs)])
            out[p] = rows
        return out


@dataclass
class Look:
    """The analysis of one look: per criterion its pairwise verdicts and dose fit; settleability."""

    states: list[CriterionState]
    pairwise: list[dict]
    """Per criterion {p: its CriterionResult} (p_value for the model-free "different")."""
    alpha: float
    all_stop: tuple[float | None, Verdict | None]
    """The walk on all criteria (today's open_p)."""


def analyse_look(world: World, pools: Mapping[float, np.ndarray], seeds: Mapping[float, int],
                 fractions: Sequence[float], resamples: int, fit_seed: int) -> Look:
    alpha = nominal_levels(fractions, ALPHA, "obf")[-1]
    states, pairwise = [], []
    for j, spec in enumerate(world.specs):
        values = {p: pools[p][:seeds[p], j] for p in pools}
        x1 = values[BASELINE_P]
        judged = {p: judge(spec, values[p], x1, alpha, plan=False) for p in pools if p < BASELINE_P}
        pairwise.append(judged)
        verdicts = {p: c.verdict for p, c in judged.items()}
        settleable = is_settleable(design_seeds(spec, x1, SETTLE_ALPHA), MAX_SEEDS)
        # an unsettleable criterion pulls no seeds and enters no answer: its fit is not needed
        dose = fit_criterion(spec, values, alpha, resamples=resamples, seed=fit_seed + j) if settleable else None
        states.append(CriterionState(spec.metric, spec.name, settleable, verdicts, dose))
    all_crit = [CriterionState(s.metric, s.name, True, s.verdicts) for s in states]
    return Look(states, pairwise, alpha, walk_stop(all_crit, [p for p in pools if p < BASELINE_P]))


def old_ps(look: Look) -> list[float]:
    """Today's schedule (open_p): p = 1 and the walk's stop p when it is inconclusive or insufficient."""
    stop, verdict = look.all_stop
    return [BASELINE_P, stop] if stop is not None and verdict in (Verdict.INCONCLUSIVE, Verdict.INSUFFICIENT) else []


def answer(look: Look, grid: Sequence[float]) -> dict[str, float]:
    """The located intervals and the 0.75 check at a look (see the module docstring)."""
    kept = [j for j, s in enumerate(look.states) if s.settleable]
    tested = sorted((p for p in grid if p < BASELINE_P), reverse=True)
    stop, _ = walk_stop([look.states[j] for j in kept], tested)
    if not kept:
        p_star = BASELINE_P
    elif stop is None:
        p_star = tested[-1]
    else:
        p_star = min((p for p in tested if p > stop), default=BASELINE_P)
    # model-free different: per criterion from the lowest p up, the criteria Bonferroni-split
    level = look.alpha / max(len(kept), 1)
    p_diff_free = None
    for j in kept:
        found = None
        for p in sorted(tested):
            c = look.pairwise[j][p]
            if not (c.verdict is Verdict.DIFFERENT and c.p_value <= level):
                break
            found = p
        if found is not None:
            p_diff_free = found if p_diff_free is None else max(p_diff_free, found)
    fits = [look.states[j].dose for j in kept]
    fits = [f for f in fits if f is not None and f.decidable]
    p_model = max((f.p_model for f in fits), default=BASELINE_P)
    p_diff_model = max((f.p_different for f in fits if f.p_different is not None), default=None)
    at = [look.states[j].verdicts.get(0.75) for j in kept]
    decided = bool(at) and all(v in (Verdict.EQUIVALENT, Verdict.DIFFERENT) for v in at)
    return {"p_star": p_star, "p_model": p_model,
            "width_free": max(0.0, p_star - (p_diff_free or 0.0)),
            "width_model": max(0.0, p_model - (p_diff_model or 0.0)),
            "decided_075": float(decided)}


def simulate(world: World, schedule: str, rng_seed: int, budget: int = 70, resamples: int = 100,
             settle: Sequence[float] = (0.75,)) -> dict[str, float]:
    """One study under ``schedule`` (old or new); the answer after its last look and the seed runs spent."""
    rng = np.random.default_rng(rng_seed)
    pools = world.pools(rng)
    grid = tuple(pools)
    seeds = {p: INITIAL for p in grid}
    spent = INITIAL * len(grid)
    fractions = [seeds[BASELINE_P] / MAX_SEEDS]
    look = analyse_look(world, pools, seeds, fractions, resamples, rng_seed)
    waves = []
    for k in range(1, LOOKS):
        left = budget - spent
        if schedule == "old":
            ps = old_ps(look)
        else:
            per_wave = left // (LOOKS - k)  # spread what is left over the looks left
            cap = per_wave // STEP - 1
            if cap < 1:
                break
            ps = list(next_wave(look.states, Plan(grid, seeds, MAX_SEEDS, settle, max_ps=cap)).ps)
        ps = [p for p in ps if seeds[p] < MAX_SEEDS]
        while ps and len(ps) * STEP > left:
            ps.pop()
        if len(ps) < 2:
            break
        for p in ps:
            seeds[p] += STEP
        spent += len(ps) * STEP
        waves.append(ps)
        fractions.append(seeds[BASELINE_P] / MAX_SEEDS)
        look = analyse_look(world, pools, seeds, fractions, resamples, rng_seed + 97 * k)
    out = answer(look, grid)
    out["spent"] = float(spent)
    return out


def load_world(name: str, shape: str) -> World:
    """A world from a committed archive: the CASES criteria's p = 1 values, seeds aligned."""
    from benchmarks.dose_calibration import baseline_values

    base = baseline_values(name)
    specs, columns = [], []
    for key in CASES[name]:
        spec, x = base[key]
        specs.append(spec)
        columns.append(x)
    return World(tuple(specs), np.column_stack(columns), SHAPES[shape])


def truth(shape: str) -> tuple[float, bool]:
    """(true p* = 1 - the true tolerated drop, whether 0.75 is truly inside the margin)."""
    g = SHAPES[shape]
    doses = tuple(round(1.0 - p, 12) for p in P_GRID[1:])
    return round(1.0 - true_tolerated(g, doses), 12), abs(float(g(np.array([0.25]))[0])) < 1.0 - 1e-9


def rates(world: World, shape: str, studies: int, seed: int, budget: int, resamples: int) -> dict[str, dict]:
    """Per schedule: the means over ``studies`` and their Monte-Carlo SEs, on the same worlds."""
    p_true, _ = truth(shape)
    out: dict[str, dict] = {}
    kept: dict[str, list[dict[str, float]]] = {}
    for schedule in ("old", "new"):
        rows = kept[schedule] = [simulate(world, schedule, seed + i, budget, resamples) for i in range(studies)]
        table: dict[str, float] = {}
        for key in ("width_model", "width_free", "decided_075", "spent"):
            x = np.array([r[key] for r in rows])
            table[key] = float(x.mean())
            table[key + "_se"] = float(x.std(ddof=1) / math.sqrt(studies)) if studies > 1 else math.nan
        table["past_model"] = float(np.mean([r["p_model"] < p_true - 1e-9 for r in rows]))
        table["past_free"] = float(np.mean([r["p_star"] < p_true - 1e-9 for r in rows]))
        out[schedule] = table
    for key in ("width_model", "width_free", "decided_075"):  # paired: the same seeds under both schedules
        x = np.array([n[key] - o[key] for n, o in zip(kept["new"], kept["old"])])
        out["new"]["diff_" + key] = float(x.mean())
        out["new"]["diff_" + key + "_se"] = float(x.std(ddof=1) / math.sqrt(studies)) if studies > 1 else math.nan
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(CASES))
    parser.add_argument("--shapes", nargs="+", default=list(SHAPES))
    parser.add_argument("--worlds", nargs="+", default=None,
                        help="env:shape pairs instead of every env x shape (e.g. hopper:flat halfcheetah:linear)")
    parser.add_argument("--studies", type=int, default=100)
    parser.add_argument("--budget", type=int, default=70, help="seed runs per study, both schedules")
    parser.add_argument("--resamples", type=int, default=100)
    args = parser.parse_args(argv)
    print(f"alpha {ALPHA} (O'Brien-Fleming over up to {LOOKS} looks), seeds {INITIAL} + {STEP} per wave up to "
          f"{MAX_SEEDS}, budget {args.budget} seed runs, {args.studies} studies per world, "
          f"{args.resamples} resamples")
    print("| env | shape | true p* | schedule | seed runs | width, model | width, model-free | P(0.75 decided) "
          "| P(past) model / free | new - old (paired): width model / model-free / P(0.75 decided) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    worlds = ([tuple(w.split(":", 1)) for w in args.worlds] if args.worlds
              else [(name, shape) for name in args.envs for shape in args.shapes])
    for name, shape in worlds:
        if True:
            start = time.time()
            world = load_world(name, shape)
            r = rates(world, shape, args.studies, zlib.crc32(f"{name}{shape}".encode()), args.budget,
                      args.resamples)
            p_true, _ = truth(shape)
            for schedule in ("old", "new"):
                t = r[schedule]
                print(f"| {name} | {shape} | {p_true:g} | {schedule} | {t['spent']:.1f} | "
                      f"{t['width_model']:.3f} ± {t['width_model_se']:.3f} | "
                      f"{t['width_free']:.3f} ± {t['width_free_se']:.3f} | "
                      f"{t['decided_075']:.2f} ± {t['decided_075_se']:.2f} | "
                      f"{t['past_model']:.3f} / {t['past_free']:.3f} | "
                      + (" / ".join(f"{t['diff_' + k]:+.3f} ± {t['diff_' + k + '_se']:.3f}"
                                    for k in ("width_model", "width_free", "decided_075"))
                         + f" |  ({time.time() - start:.0f} s)" if schedule == "new" else "|"), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
