"""Calibration of Lan-DeMets O'Brien-Fleming spending (analysis/spending.py) on seed-wave studies built from
the committed archives' real p = 1 seeds.

A study of one criterion: two arms of whole p = 1 seeds resampled from a committed study (results/<env>/archive,
the per-seed values the analysis itself builds, :func:`benchmarks.dose_calibration.baseline_values`), the p
arm moved by exactly one margin on the criterion's harmful side (each edge of a two-sided one in turn: a
boundary null for both claims). Seeds arrive in waves (5 per arm per wave up to 20: looks at 5, 10, 15, 20
seeds, information fractions 0.25 .. 1; or a skipped wave, 5, 10, 20); at each look the criterion's interval
is judged at that look's nominal one-sided level and the study stops at its first decisive verdict.
"false eq" is P(the first decisive verdict is "equivalent"), "false diff" P(it is "different"); both are
false at the margin's edge and must stay at or below alpha (the family level the plan spends). Beside them, on
the same samples, the even split (alpha / looks at every look) and the positive control: no shift (a p that
loses nothing), P(equivalent at some look), on the first 2000 studies of the cell.

The interval is the one :func:`analysis.criteria.judge` computes for a difference-scale criterion without a
ceiling (each side's SD floored at the spec's floor; Welch df at the equal counts of a wave), here vectorised
over the studies (as tail probabilities of the t statistic, so one pass serves every rule's level); every cell checks it against ``judge`` itself on its first ``--check`` studies (the verdicts
must agree look by look, or the script stops). Criteria on the ratio-of-means scale (kl's levels, Fieller)
and capped returns (the ceiling guard) are run through ``judge`` directly, at ``--judge-studies`` studies
and on the first plan only.

    nice -n 19 .venv/bin/python benchmarks/spending_calibration.py                     # every env, 20,000 per cell
    nice -n 19 .venv/bin/python benchmarks/spending_calibration.py --envs hopper --studies 2000
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from analysis.criteria import SCALE_RATIO, CriterionSpec, judge  # noqa: E402
from analysis.model import Harm, Verdict  # noqa: E402
from analysis.spending import look_fractions, nominal_levels  # noqa: E402

PLANS: dict[str, tuple[int, ...]] = {"5/10/15/20": (5, 10, 15, 20), "5/10/-/20": (5, 10, 20)}
"""Seeds per arm at each look; the plan's maximum is 20 (a skipped wave keeps the maximum)."""
MAX_SEEDS = 20
EQ, DIFF, NONE = 1, 2, 0
ENVS = ("cartpole", "acrobot", "lunarlander", "halfcheetah", "hopper")


def edges(spec: CriterionSpec) -> tuple[int, ...]:
    return {Harm.DECREASE: (-1,), Harm.INCREASE: (1,), Harm.BOTH: (-1, 1)}[spec.harm]


def shifted(spec: CriterionSpec, x: np.ndarray, edge: int) -> np.ndarray:
    s = edge * spec.margin
    return x * math.exp(s) if spec.scale == SCALE_RATIO else x + s


def _tails(spec: CriterionSpec, a: np.ndarray, b: np.ndarray) -> dict[str, np.ndarray]:
    """One-sided tail probabilities of judge's difference-scale interval, a, b (S, n) with equal n: the
    interval's lower end is above x at level alpha iff t.sf((d - x) / se, df) < alpha (its upper end below
    x iff t.sf((x - d) / se, df) < alpha), so one pass serves every level."""
    n = a.shape[1]
    s_p = np.maximum(a.std(axis=1, ddof=1), spec.sd_floor)
    s_1 = np.maximum(b.std(axis=1, ddof=1), spec.sd_floor)
    va, vb = s_p ** 2 / n, s_1 ** 2 / n
    d = a.mean(axis=1) - b.mean(axis=1)
    se = np.sqrt(va + vb)
    m = spec.margin
    with np.errstate(divide="ignore", invalid="ignore"):
        df = np.where(va + vb > 0, (va + vb) ** 2 / (va * va / (n - 1) + vb * vb / (n - 1)), np.inf)

        def tail(z: np.ndarray) -> np.ndarray:
            return np.where(np.isnan(z), 1.0, stats.t.sf(np.nan_to_num(z, nan=0.0), df))

        return {"low>-m": tail((d + m) / se), "high<m": tail((m - d) / se),
                "low>m": tail((d - m) / se), "high<-m": tail((-m - d) / se)}


def _verdicts(spec: CriterionSpec, tails: dict[str, np.ndarray], alpha: float) -> np.ndarray:
    """Verdict codes at level alpha from :func:`_tails`."""
    ok = {k: v < alpha for k, v in tails.items()}
    if spec.harm is Harm.DECREASE:
        eq, diff = ok["low>-m"], ok["high<-m"]
    elif spec.harm is Harm.INCREASE:
        eq, diff = ok["high<m"], ok["low>m"]
    else:
        eq, diff = ok["low>-m"] & ok["high<m"], ok["low>m"] | ok["high<-m"]
    return np.where(eq, EQ, np.where(diff, DIFF, NONE))


def _judged(spec: CriterionSpec, a: np.ndarray, b: np.ndarray, alpha: float) -> np.ndarray:
    code = {Verdict.EQUIVALENT: EQ, Verdict.DIFFERENT: DIFF}
    return np.array([code.get(judge(spec, x, y, alpha, plan=False).verdict, NONE) for x, y in zip(a, b)])


def vectorised(spec: CriterionSpec) -> bool:
    return spec.scale != SCALE_RATIO and spec.ceiling is None


def first_decisions(spec: CriterionSpec, a: np.ndarray, b: np.ndarray, looks: Sequence[int],
                    rules: dict[str, Sequence[float]], use_judge: bool) -> dict[str, np.ndarray]:
    """Per rule (its levels per look), the code of each study's first decisive verdict (NONE: never)."""
    out = {r: np.full(a.shape[0], NONE) for r in rules}
    for k, n in enumerate(looks):
        tails = None if use_judge else _tails(spec, a[:, :n], b[:, :n])
        for rule, levels in rules.items():
            v = (_judged(spec, a[:, :n], b[:, :n], levels[k]) if use_judge
                 else _verdicts(spec, tails, levels[k]))  # type: ignore[arg-type]
            fresh = (out[rule] == NONE) & (v != NONE)
            out[rule][fresh] = v[fresh]
    return out


def cell(spec: CriterionSpec, base: np.ndarray, edge: int, plan: tuple[int, ...], alpha: float, studies: int,
         rng: np.random.Generator, check: int, controls: int = 2000) -> dict[str, float]:
    use_judge = not vectorised(spec)
    fr = look_fractions(plan, MAX_SEEDS)
    rules = {r: nominal_levels(fr, alpha, r) for r in ("obf", "pocock", "even")}
    a0 = base[rng.integers(0, base.size, (studies, MAX_SEEDS))]
    b = base[rng.integers(0, base.size, (studies, MAX_SEEDS))]
    a = shifted(spec, a0, edge)
    if not use_judge and check:  # the vectorised interval against judge itself, look by look
        for n, level in zip(plan, rules["obf"]):
            fast = _verdicts(spec, _tails(spec, a[:check, :n], b[:check, :n]), level)
            slow = _judged(spec, a[:check, :n], b[:check, :n], level)
            if not np.array_equal(fast, slow):
                raise SystemExit(f"vectorised verdicts differ from judge on {spec.metric} {spec.name}")
    out: dict[str, float] = {}
    first = first_decisions(spec, a, b, plan, rules, use_judge)
    control = first_decisions(spec, a0[:controls], b[:controls], plan, rules, use_judge)
    for rule in rules:
        out[rule + ".eq"] = float(np.mean(first[rule] == EQ))
        out[rule + ".diff"] = float(np.mean(first[rule] == DIFF))
        out[rule + ".control"] = float(np.mean(control[rule] == EQ))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    from benchmarks.dose_calibration import baseline_values

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", nargs="+", default=list(ENVS), choices=ENVS)
    ap.add_argument("--alpha", type=float, default=0.05, help="the family level the plan spends (default 0.05)")
    ap.add_argument("--studies", type=int, default=20_000)
    ap.add_argument("--judge-studies", type=int, default=2000, help="studies of a cell judged by judge itself")
    ap.add_argument("--check", type=int, default=200, help="studies checked against judge per cell")
    ap.add_argument("--plans", nargs="+", default=list(PLANS), choices=list(PLANS))
    ap.add_argument("--no-judge", action="store_true", help="leave out the ratio and capped criteria (slow)")
    ap.add_argument("--criteria", nargs="*", help="only these, as metric:criterion")
    ap.add_argument("--seed", type=int, default=34)
    ap.add_argument("--skip", type=int, default=0, help="leave out the first N criteria of the first env (resume)")
    args = ap.parse_args(argv)
    if not (0.0 < args.alpha < 0.5) or args.studies < 1 or args.judge_studies < 1:
        ap.error("--alpha must lie in (0, 0.5) and --studies, --judge-studies be >= 1")
    print(f"alpha {args.alpha:g}; {args.studies} studies per cell ({args.judge_studies} through judge for ratio and "
          f"capped criteria); MC SE at alpha {math.sqrt(args.alpha * (1 - args.alpha) / args.studies):.4f}")
    for name, plan in PLANS.items():
        for rule in ("obf", "pocock"):
            levels = nominal_levels(look_fractions(plan, MAX_SEEDS), args.alpha, rule)
            print(f"plan {name}: {rule} levels {', '.join(f'{x:.5f}' for x in levels)}")
    print("| env | criterion | edge | plan | studies | false eq, obf | false diff, obf | false eq, Pocock "
          "| false diff, Pocock | false eq, even | false diff, even | accepted at no loss, obf / Pocock / even |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    t0 = time.time()
    worst: dict[str, tuple[float, str]] = {}
    for first, name in enumerate(args.envs):
        k = ENVS.index(name)  # a cell's samples depend on its env, criterion, edge and plan alone
        for j, ((metric, crit), (spec, base)) in enumerate(sorted(baseline_values(name).items())):
            if args.criteria and f"{metric}:{crit}" not in args.criteria:
                continue
            if first == 0 and j < args.skip:
                continue
            for edge in edges(spec):
                for q, plan_name in enumerate(args.plans):
                    if not vectorised(spec) and (q or args.no_judge):  # judge itself is slow: the first plan only
                        continue
                    n = args.studies if vectorised(spec) else args.judge_studies
                    rng = np.random.default_rng([args.seed, k, j, edge + 1, q])
                    r = cell(spec, base, edge, PLANS[plan_name], args.alpha, n, rng, args.check if q == 0 else 0)
                    se = lambda x: math.sqrt(max(x, 1e-12) * (1 - x) / n)  # noqa: E731
                    print(f"| {name} | {metric} {crit} | {'+M' if edge > 0 else '-M'} | {plan_name} | {n} "
                          f"| {r['obf.eq']:.4f} +- {se(r['obf.eq']):.4f} | {r['obf.diff']:.4f} +- {se(r['obf.diff']):.4f} "
                          f"| {r['pocock.eq']:.4f} | {r['pocock.diff']:.4f} "
                          f"| {r['even.eq']:.4f} | {r['even.diff']:.4f} "
                          f"| {r['obf.control']:.3f} / {r['pocock.control']:.3f} / {r['even.control']:.3f} |",
                          flush=True)
                    for key in ("obf.eq", "obf.diff", "pocock.eq", "pocock.diff"):
                        z = (r[key] - args.alpha) / math.sqrt(args.alpha * (1 - args.alpha) / n)
                        rule = key.split(".")[0]
                        if z > worst.get(rule, (-math.inf, ""))[0]:
                            worst[rule] = (z, f"{name} {metric} {crit} {plan_name} {key} {r[key]:.4f}")
    for rule, (z, where) in worst.items():
        print(f"{rule}: largest excess over alpha {z:.2f} MC SE ({where})")
    print(f"{time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
