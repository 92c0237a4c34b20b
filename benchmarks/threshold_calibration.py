"""Calibration of the threshold rule on simulated studies: error rates, power, p* errors, CI coverage.

    .venv/bin/python benchmarks/threshold_calibration.py            # full tables (~10 min on one core)
    .venv/bin/python benchmarks/threshold_calibration.py --quick    # a tenth of the studies (~1 min)

Prints four tables (not a timing measurement; run it under the shared lock on a shared machine):

1. Final-return criterion, new rule (analysis.analyse on simulated studies) beside the first rule
   (study/threshold.py before its first rewrite, loaded from git history): for 3, 5, 10 seeds per side x seed
   SD 4%, 10%, 20% of the mean x true return drop 0, 10%, 20%, 30%. Baseline mean 100, random-policy
   return 0, so the new margin is 10% of the baseline's seed mean (about 10); the old margin was
   max(10% of |baseline mean|, 4 pooled across-seed SDs). A drop >= 10% (the margin) makes a claim of
   equivalence false: "eq" there is the false-equivalence rate (it must stay <= alpha = 0.05 at the
   margin's edge, 10%, and fall beyond it); "diff" is the detection rate. At drop 0, "eq" is power.
   The old rule's SD is pooled over 7 groups of seeds (the default grid), as in a real study.
2. Whole grids (p = 1, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5; seed SD 4%, 10%, 20% of the mean, the last
   Hopper-like): true p* = 0.75 (p <= 0.7 lose 25% of the return), and a null grid (no p differs: true
   p* = 0.5). Rates of a wrong claim (a p* below the truth: a p with a 25% drop accepted), of the right
   p*, and of a stop for lack of evidence (the new rule's "inconclusive"/"insufficient"; p* above the
   truth).
3. Coverage of the two-sided 90% and 95% intervals of a difference of seed means: Welch t against the
   percentile bootstrap (scipy.stats.bootstrap, 2000 resamples), normal seeds, equal and unequal SDs.
4. The margin's edge (a 10% drop) through ``judge`` with the spec analyse builds, beside a rule that never
   decides, the first rule's margin and a normal instead of a t quantile, all on the same samples, and
   the positive control at the design seed count: the big version of
   tests/test_threshold_calibration.py's test_a_drop_at_the_margin_is_called_equivalent_at_most_alpha_often.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import ModuleType

import numpy as np
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from analysis.criteria import CriterionSpec  # noqa: E402
from analysis.margins import EnvFacts, Margins  # noqa: E402
from analysis.statistics import decide, floored_sd  # noqa: E402
from analysis import (  # noqa: E402
    Harm, History, RunKey, SeedRun, ThresholdWarning, Verdict, analyse, difference_interval, seeds_needed,
)
from benchmarks.calibration_shapes import (  # noqa: E402
    Rates, Rule, level_spec, never_decide, new_rule, old_verdict, tally,
)
from trainables.ppo.metrics import EVAL_RETURN, RETURN_MEAN, STABILITY_METRICS  # noqa: E402

ENV = "Sim-v0"
FACTS = {ENV: EnvFacts(0.0, 1)}
SEEDS = (3, 5, 10)
SDS = (0.04, 0.10, 0.20)
DROPS = (0.0, 0.10, 0.20, 0.30)
GRID = (1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5)


def old_rule_module() -> ModuleType | None:
    """study/threshold.py as it was before the first rewrite (the newest version with AgreementCriteria;
    the analysis now lives in analysis/)."""
    try:
        revs = subprocess.run(["git", "log", "--format=%H", "--", "study/threshold.py"], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout.split()
        for rev in revs:
            shown = subprocess.run(["git", "show", f"{rev}:study/threshold.py"], cwd=ROOT, capture_output=True,
                                   text=True)
            if shown.returncode:  # the commit that moved the analysis into analysis/ has no such file
                continue
            text = shown.stdout
            if "class AgreementCriteria" in text:
                path = Path(tempfile.mkdtemp()) / "old_threshold.py"
                path.write_text(text)
                spec = importlib.util.spec_from_file_location("old_threshold", path)
                assert spec is not None and spec.loader is not None
                module = importlib.util.module_from_spec(spec)
                sys.modules["old_threshold"] = module
                spec.loader.exec_module(module)
                print(f"old rule: study/threshold.py at {rev[:10]}")
                return module
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"old rule not available ({exc}); its columns are left out")
    return None


# -- table 1 -----------------------------------------------------------------------------------------------

def eval_only_study(finals: dict[float, np.ndarray]) -> dict[RunKey, SeedRun]:
    """Runs holding only eval_return, each seed's 10 evaluations equal to its final return (so the final
    return is exactly the simulated seed value); the other criteria are then insufficient and unused."""
    steps = np.linspace(10_000.0, 100_000.0, 10)
    return {RunKey(ENV, p, s): SeedRun({EVAL_RETURN: History(steps, np.full(10, v))})
            for p, values in finals.items() for s, v in enumerate(values)}


def new_return_rates(n: int, sd: float, drop: float, studies: int, rng: np.random.Generator) -> dict[Verdict, float]:
    counts = dict.fromkeys(Verdict, 0)
    for _ in range(studies):
        finals = {1.0: rng.normal(100.0, 100.0 * sd, n), 0.9: rng.normal(100.0 * (1 - drop), 100.0 * sd, n)}
        verdict = analyse(eval_only_study(finals), FACTS).envs[ENV].verdicts[(0.9, EVAL_RETURN)].verdict
        counts[verdict] += 1
    return {v: c / studies for v, c in counts.items()}


def old_return_rates(old: ModuleType, n: int, sd: float, drop: float, studies: int,
                     rng: np.random.Generator) -> tuple[float, float]:
    """(agrees, does not agree) rates of the old final-return criterion, SD pooled over 7 seed groups."""
    criteria = old.AgreementCriteria()
    agrees = 0
    for _ in range(studies):
        base, test = rng.normal(100.0, 100.0 * sd, n), rng.normal(100.0 * (1 - drop), 100.0 * sd, n)
        others = [rng.normal(100.0, 100.0 * sd, n) for _ in range(5)]
        comp = old.compare_final_return(test, base, old.seed_scale([base, test, *others]), criteria)
        agrees += comp.verdict is old.Verdict.AGREES
    return agrees / studies, 1 - agrees / studies


def table_1(studies: int, old_studies: int, old: ModuleType | None) -> None:
    print(f"\n1. final-return criterion: {studies} simulated studies per cell (new rule, analyse), "
          f"{old_studies} (old rule); baseline mean 100, random 0, new margin 10% of the baseline seed mean; "
          "alpha = 0.05 (90% Welch interval)")
    print("   eq = called equivalent ('agrees' for the old rule), diff = called different ('does not agree'), "
          "inc = inconclusive or insufficient")
    head = f"{'seeds':>5} {'sd':>4} {'drop':>4} | {'new eq':>6} {'diff':>6} {'inc':>6}"
    if old is not None:
        head += f" | {'old eq':>6} {'diff':>6}"
    print(head)
    rng = np.random.default_rng(2024)
    for n in SEEDS:
        for sd in SDS:
            for drop in DROPS:
                r = new_return_rates(n, sd, drop, studies, rng)
                line = (f"{n:>5} {sd:>4.0%} {drop:>4.0%} | {r[Verdict.EQUIVALENT]:>6.3f} "
                        f"{r[Verdict.DIFFERENT]:>6.3f} {r[Verdict.INCONCLUSIVE] + r[Verdict.INSUFFICIENT]:>6.3f}")
                if old is not None:
                    agrees, disagrees = old_return_rates(old, n, sd, drop, old_studies, rng)
                    line += f" | {agrees:>6.3f} {disagrees:>6.3f}"
                print(line)
    print(f"   Monte-Carlo SE of a rate near 0.05: {math.sqrt(0.05 * 0.95 / studies):.4f} (new), "
          f"{math.sqrt(0.05 * 0.95 / old_studies):.4f} (old)")


# -- table 2 -----------------------------------------------------------------------------------------------

def grid_study(drops: dict[float, float], n: int, sd: float, rng: np.random.Generator) -> dict[RunKey, SeedRun]:
    """Whole study for the new rule: return noise only (seed SD sd of the mean), every other stability
    metric identical in every run, so the walk turns on the return alone."""
    steps = np.arange(1, 101) * 1000.0
    flat = History(steps, np.linspace(1.0, 0.5, steps.size))
    others = {m: flat for m in STABILITY_METRICS if m != EVAL_RETURN} | {RETURN_MEAN: flat}
    curve = np.minimum(steps[1::2] / 40_000.0, 1.0) * 100.0
    return {RunKey(ENV, p, s): SeedRun({**others, EVAL_RETURN: History(steps[1::2], curve * rng.normal(1.0 - d, sd))})
            for p, d in drops.items() for s in range(n)}


def old_grid_p_star(old: ModuleType, finals: dict[float, np.ndarray]) -> float:
    """The old walk on the return alone (the other metrics identical, so they always agreed)."""
    criteria = old.AgreementCriteria()
    sd = old.seed_scale(list(finals.values()))
    p_star = 1.0
    for p in sorted((p for p in finals if p < 1.0), reverse=True):
        if old.compare_final_return(finals[p], finals[1.0], sd, criteria).verdict is not old.Verdict.AGREES:
            break
        p_star = p
    return p_star


def table_2(studies: int, old_studies: int, old: ModuleType | None) -> None:
    print(f"\n2. whole grids p = {', '.join(f'{p:g}' for p in GRID)}: {studies} studies per row (new rule, "
          f"analyse), {old_studies} (old rule)")
    print(f"{'grid':<22} {'sd':>4} {'seeds':>5} | {'new wrong':>9} {'right':>6} {'stopped':>7} | {'old wrong':>9} "
          f"{'right':>6} {'early':>6}")
    rng = np.random.default_rng(7)
    cases = (("true p* 0.75, 25% drop", {p: (0.25 if p < 0.75 else 0.0) for p in GRID}, 0.75),
             ("null grid (p* 0.5)", dict.fromkeys(GRID, 0.0), 0.5))
    rows = [(name, drops, truth, sd, n) for name, drops, truth in cases for sd in SDS for n in SEEDS]
    for name, drops, truth, sd, n in rows:
        wrong = right = early = 0
        for _ in range(studies):
            p_star = analyse(grid_study(drops, n, sd, rng), FACTS).envs[ENV].p_star
            wrong += p_star < truth
            right += p_star == truth
            early += p_star > truth
        line = (f"{name:<22} {sd:>4.0%} {n:>5} | {wrong / studies:>9.3f} {right / studies:>6.3f} "
                f"{early / studies:>7.3f} |")
        if old is not None:
            o_wrong = o_right = o_early = 0
            for _ in range(old_studies):
                finals = {p: rng.normal(100.0 * (1 - d), 100.0 * sd, n) for p, d in drops.items()}
                p_star = old_grid_p_star(old, finals)
                o_wrong += p_star < truth
                o_right += p_star == truth
                o_early += p_star > truth
            line += f" {o_wrong / old_studies:>9.3f} {o_right / old_studies:>6.3f} {o_early / old_studies:>6.3f}"
        print(line)
    print("   wrong = p* below the truth (a p that lost 25% accepted); stopped/early = p* above it (for the new rule: "
          "the walk stopped at an inconclusive or insufficient p, i.e. 'more seeds needed')")


# -- table 3 -----------------------------------------------------------------------------------------------

def bootstrap_interval(a: np.ndarray, b: np.ndarray, level: float, seed: int) -> tuple[float, float]:
    res = stats.bootstrap((a, b), lambda x, y, axis: np.mean(x, axis=axis) - np.mean(y, axis=axis),
                          vectorized=True, paired=False, n_resamples=2000, confidence_level=level,
                          method="percentile", rng=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def table_3(studies: int) -> None:
    print(f"\n3. coverage of a difference of seed means (true difference 0), {studies} simulated pairs per row; "
          "normal seeds; percentile bootstrap with 2000 resamples")
    print(f"{'seeds':>5} {'sd ratio':>8} | {'Welch 90%':>9} {'boot 90%':>9} | {'Welch 95%':>9} {'boot 95%':>9}")
    rng = np.random.default_rng(11)
    for n in SEEDS:
        for ratio in (1.0, 2.0):
            hits = {"w90": 0, "b90": 0, "w95": 0, "b95": 0}
            for i in range(studies):
                a, b = rng.normal(0.0, ratio, n), rng.normal(0.0, 1.0, n)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # degenerate resamples at n = 3
                    for level, key in ((0.9, "90"), (0.95, "95")):
                        w = difference_interval(a, b, level)
                        hits["w" + key] += w.low <= 0.0 <= w.high
                        lo, hi = bootstrap_interval(a, b, level, seed=i)
                        hits["b" + key] += lo <= 0.0 <= hi
            print(f"{n:>5} {ratio:>8g} | {hits['w90'] / studies:>9.3f} {hits['b90'] / studies:>9.3f} | "
                  f"{hits['w95'] / studies:>9.3f} {hits['b95'] / studies:>9.3f}")
    print(f"   Monte-Carlo SE of a coverage near 0.9: {math.sqrt(0.09 / studies):.4f}")


# -- table 4: the margin's edge against wrong rules (tests/test_threshold_calibration.py, bigger) ----------

def z_rule(spec: CriterionSpec, x_p: np.ndarray, x_1: np.ndarray, alpha: float) -> Verdict:
    """A plausible bug: the rule's floored interval with the normal quantile instead of the t quantile."""
    se = math.sqrt(floored_sd(x_p, spec.sd_floor) ** 2 / x_p.size + floored_sd(x_1, spec.sd_floor) ** 2 / x_1.size)
    d, half = float(np.mean(x_p) - np.mean(x_1)), float(stats.norm.ppf(1.0 - alpha)) * se
    return decide(d - half, d + half, spec.margin, spec.harm)


def first_rule(spec: CriterionSpec, x_p: np.ndarray, x_1: np.ndarray, alpha: float) -> Verdict:
    """The first rule's final-return margin, max(10% of the baseline's mean, 4 seed SDs pooled over both
    sides), with a Welch t interval (the first rule's was a percentile bootstrap; its margin is what made
    it accept drops; table 1 runs the rule itself)."""
    pooled = math.sqrt((np.var(x_p, ddof=1) * (x_p.size - 1) + np.var(x_1, ddof=1) * (x_1.size - 1))
                       / (x_p.size + x_1.size - 2))
    return old_verdict(x_p, x_1, max(spec.margin, 4.0 * pooled), spec.harm, alpha)


EDGE_RULES: dict[str, Rule] = {"new": new_rule, "never": never_decide, "first": first_rule, "z": z_rule}


def return_spec(base: np.ndarray) -> CriterionSpec:
    """The final-return spec analyse builds from the baseline's seeds (random return 0, no bound)."""
    return level_spec(Harm.DECREASE, Margins().return_margin(float(np.mean(base)), 0.0))


def return_rates(n: int, sd: float, drop: float, studies: int, seed: int, alpha: float = 0.05,
                 rules: Mapping[str, Rule] = EDGE_RULES) -> Rates:
    """Final-return verdicts of simulated (p, baseline) pairs, every rule on the same samples: baseline
    mean 1, random 0, so the margin is 0.1 x the baseline's seed mean; p's mean is 1 - drop; seed SD sd."""
    rng = np.random.default_rng(seed)

    def samples() -> Iterator[tuple[CriterionSpec, np.ndarray, np.ndarray]]:
        for _ in range(studies):
            base, test = rng.normal(1.0, sd, n), rng.normal(1.0 - drop, sd, n)
            yield return_spec(base), test, base

    return tally(samples(), alpha, rules)


def table_4(studies: int) -> None:
    print(f"\n4. the margin's edge (drop 10%) through judge, every rule on the same {studies} samples per row; "
          "accepted: no drop at the design seed count (80% power promised), 500 studies")
    print(f"{'seeds':>5} {'sd':>4} | {'new':>6} {'z':>6} {'first':>6} {'never':>6} | {'design n':>8} {'accepted':>8}")
    for n in SEEDS:
        for sd in (0.04, 0.2):
            r = return_rates(n, sd, 0.10, studies, seed=100 * n + int(sd * 100))
            design = seeds_needed(0.0, 0.1, sd, sd, Harm.DECREASE, 0.05).n
            ok = return_rates(design, sd, 0.0, 500, seed=n + int(sd * 100), rules={"new": new_rule}) if design else None
            print(f"{n:>5} {sd:>4.0%} | {r.eq('new'):>6.4f} {r.eq('z'):>6.4f} {r.eq('first'):>6.4f} {r.eq('never'):>6.4f} | "
                  f"{design!s:>8} {ok.eq('new') if ok else float('nan'):>8.3f}")
    print(f"   Monte-Carlo SE of a rate near 0.05: {math.sqrt(0.05 * 0.95 / studies):.4f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--studies", type=int, default=2000, help="simulated studies per cell of table 1")
    parser.add_argument("--old-studies", type=int, default=500, help="per cell for the old rule (bootstrap: slow)")
    parser.add_argument("--grids", type=int, default=200, help="whole studies per row of table 2")
    parser.add_argument("--coverage", type=int, default=1000, help="simulated pairs per row of table 3")
    parser.add_argument("--quick", action="store_true", help="a tenth of every count")
    args = parser.parse_args(argv)
    if args.quick:
        args.studies, args.old_studies, args.grids, args.coverage = (max(n // 10, 20) for n in (
            args.studies, args.old_studies, args.grids, args.coverage))
    warnings.simplefilter("ignore", ThresholdWarning)  # the eval-only studies note their missing metrics
    print(f"margins: {Margins().to_dict()}")
    start = time.perf_counter()
    old = old_rule_module()
    table_1(args.studies, args.old_studies, old)
    table_2(args.grids, max(args.grids, args.old_studies), old)
    table_3(args.coverage)
    table_4(args.studies)
    print(f"\n({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
