"""From runs to p*: the criteria of every (p, metric), the all-metric walk, the per-metric walks, p_different.

Input: per run (env_id, p, seed) a :class:`~analysis.model.SeedRun`. For every environment, every p < 1
and every stability metric, each criterion is judged (:func:`analysis.criteria.judge`); a metric takes
the most serious verdict of its decidable criteria; p* is the last p of the fixed-sequence walk down from
p = 1 that is equivalent on all six metrics, and each metric also gets its own walk. p_different is the
largest p with a difference shown by per-criterion fixed sequences from the lowest p upward that share
alpha Holm-style (:func:`different_sequence`).
docs/analysis.md has the method and its calibration.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from analysis.criteria import (
    SCALE_DIFFERENCE, SCALE_LOG_RATIO, SCALE_RATIO, Ceiling, CriterionSpec, Sample, deciding, final_return, judge,
    seed_mean_curve, variability, window_values, observed_ceiling,
)
from analysis.margins import LOG_LEVEL_METRICS, RATIO_LEVEL_METRICS, EnvFacts, Margins
from analysis.model import (
    BASELINE_P, DEFAULT_ALPHA, DEFAULT_KL_ESTIMATE, KL_ESTIMATES, MIN_SEEDS, CriterionResult, DivergedSeed,
    EnvResult, Harm, MetricVerdict, MetricWalk, RunKey, SeedRun, Span, ThresholdAnalysis, ThresholdError,
    ThresholdWarning, Verdict, Windows, combine,
)
from analysis.settle import design_seeds, is_settleable
from analysis.spending import SpendingError, nominal_levels
from records.names import STATUS_DIVERGED
from trainables.ppo.metrics import EVAL_RETURN, KL, RETURN_MEAN, STABILITY_METRICS

LEVEL_WINDOWS: tuple[str, ...] = ("tail", "learning")
"""The windows of the level and variability criteria."""


def metric_verdict(metric: str, p: float, criteria: tuple[CriterionResult, ...]) -> MetricVerdict:
    """A metric's verdict from its criteria: the most serious verdict among the decidable ones, with
    ``not decidable`` added for each kind of criterion (final return, level, variability) that no window
    can decide. So a learning window too short to judge leaves the tail to decide, but a level that no
    window can judge (no margin) keeps the metric from being equivalent."""
    decidable = [c for c in criteria if c.verdict is not Verdict.NOT_DECIDABLE]
    kinds: dict[str, list[CriterionResult]] = {}
    for c in criteria:
        kinds.setdefault(c.name.split("_")[0], []).append(c)
    undecided = [cs[0] for cs in kinds.values() if all(c.verdict is Verdict.NOT_DECIDABLE for c in cs)]
    verdict = combine([c.verdict for c in decidable] + [Verdict.NOT_DECIDABLE] * len(undecided))
    return MetricVerdict(metric, p, verdict, deciding(decidable + undecided, verdict), criteria)


def _walk(p_values: tuple[float, ...], verdict_of: Mapping[float, Verdict]) -> tuple[float, float | None]:
    """(p*, stop p) of the fixed-sequence walk down from 1 over ``verdict_of`` (p -> verdict)."""
    p_star = BASELINE_P
    for p in p_values:
        if verdict_of[p] is not Verdict.EQUIVALENT:
            return p_star, p
        p_star = p
    return p_star, None


def metric_walks(p_values: tuple[float, ...], verdicts: Mapping[tuple[float, str], MetricVerdict],
                 metrics: tuple[str, ...] = STABILITY_METRICS) -> dict[str, MetricWalk]:
    """Each metric's own walk: its lowest p such that it and every larger tested p are equivalent on it.

    Each walk is a fixed sequence of its own, so each metric's claim holds at alpha' on its own; the six
    are not a joint claim (the all-metric p* is).
    """
    out: dict[str, MetricWalk] = {}
    for metric in metrics:
        p_star, stop = _walk(p_values, {p: verdicts[(p, metric)].verdict for p in p_values})
        if stop is None:
            reason = (f"equivalent at every tested p (down to p = {p_values[-1]:g})" if p_values
                      else "no p below 1 was tested")
            out[metric] = MetricWalk(metric, p_star, None, None, None, reason)
            continue
        v = verdicts[(stop, metric)]
        out[metric] = MetricWalk(metric, p_star, stop, v.verdict, v.deciding.name,
                                 f"p = {stop:g}: {v.deciding.name} {v.verdict.value}")
    return out


def different_sequence(p_values: tuple[float, ...], verdicts: Mapping[tuple[float, str], MetricVerdict],
                       alpha: float) -> tuple[set[tuple[float, str, int]], int]:
    """The (p, metric, criterion index) shown different at family-wise level alpha, and the family's size.

    Each criterion is a fixed sequence of its own from the lowest p upward: its hypothesis at a p is only
    tested once it was rejected at every lower tested p, so it moves up only while the lower p was shown
    different. The sequences share alpha by a Holm-type graphical procedure (Bretz et al. 2009): each
    starts with alpha / (number of sequences) at its lowest p; a rejection passes its share on to the same
    criterion's next p up, and a sequence rejected to its top spreads its share evenly over the others
    (Holm's step). At the lowest p every criterion starts at alpha / K (Holm's first step, K criteria);
    above it a criterion is tested at the share its own sequence carried up. It replaces Holm over every test of every p (each test then paid
    for the 147 others); the family-wise error stays at alpha whatever the p-values' dependence.
    Hypotheses without a p-value (not decidable, insufficient, NaN) are left out of their sequence.
    """
    chains: dict[tuple[str, int], list[tuple[float, str, int]]] = {}
    for p in sorted(p_values):  # lowest p first
        for m in STABILITY_METRICS:
            for i, c in enumerate(verdicts[(p, m)].criteria):
                if c.verdict not in (Verdict.NOT_DECIDABLE, Verdict.INSUFFICIENT) and math.isfinite(c.p_value):
                    chains.setdefault((m, i), []).append((p, m, i))
    size = sum(len(c) for c in chains.values())
    weight = {k: 1.0 / len(chains) for k in chains}
    head = {k: 0 for k in chains}
    rejected: set[tuple[float, str, int]] = set()
    moved = True
    while moved:
        moved = False
        for k in sorted(weight):
            p, m, i = chains[k][head[k]]
            if verdicts[(p, m)].criteria[i].p_value <= alpha * weight[k]:
                rejected.add((p, m, i))
                head[k] += 1
                if head[k] == len(chains[k]):  # done: its share goes to the others
                    share = weight.pop(k)
                    for other in weight:
                        weight[other] += share / len(weight)
                moved = True
                break
    return rejected, size


def _different_family(p_values: tuple[float, ...], verdicts: dict[tuple[float, str], MetricVerdict],
                      alpha: float) -> tuple[dict[tuple[float, str], MetricVerdict], int]:
    """The verdicts with ``different_holm`` set on every criterion :func:`different_sequence` rejects at
    family-wise alpha; and the family's size."""
    rejected, size = different_sequence(p_values, verdicts, alpha)
    out = dict(verdicts)
    for p, m, i in sorted(rejected):
        v = out[(p, m)]
        criteria = list(v.criteria)
        criteria[i] = replace(criteria[i], different_holm=True)
        out[(p, m)] = MetricVerdict(v.metric, v.p, v.verdict,
                                    criteria[i] if v.deciding is v.criteria[i] else v.deciding, tuple(criteria))
    return out, size


class _Env:
    """The per-seed values of one environment's runs, built once and judged per p."""

    def __init__(self, env_id: str, runs: Mapping[RunKey, SeedRun], facts: EnvFacts, margins: Margins,
                 windows: Windows, kl_estimate: str, note) -> None:  # type: ignore[no-untyped-def]
        self.env_id, self.runs, self.facts, self.margins, self.windows = env_id, runs, facts, margins, windows
        self.note = note
        self.p_found = sorted({k.p for k in runs}, reverse=True)
        self.budget = max(run.last_step for run in runs.values())
        self.source = {m: m for m in STABILITY_METRICS}
        if not any(kl_estimate in run.histories for run in runs.values()) and kl_estimate != KL:
            if any(KL in run.histories for run in runs.values()):
                note(f"no run logged {kl_estimate!r}: the kl criteria judge {KL!r} (the paper's in-update "
                     "estimate, which depends on the number of optimizer steps)")
                kl_estimate = KL
        self.kl_estimate = kl_estimate
        self.source[KL] = kl_estimate
        self.missing = {m for m in STABILITY_METRICS
                        if not any(self.source[m] in run.histories for run in runs.values())}
        for metric in sorted(self.missing):
            note(f"metric {self.source[metric]!r} is missing from every run: its criteria are not decidable")

    # -- final return and windows ---------------------------------------------------------------------

    def finals(self) -> tuple[dict[float, Sample], Span]:
        span = Span((1.0 - self.windows.final_fraction) * self.budget, self.budget)
        finals: dict[float, Sample] = {p: Sample() for p in self.p_found}
        for key, run in sorted(self.runs.items()):
            value, count = final_return(run, span, self.facts.random_return)
            if math.isfinite(value):
                finals[key.p].values[key.seed] = value
                finals[key.p].counts.append(count)
            else:
                self.note(f"p={key.p:g} seed={key.seed}: no eval_return in the final window "
                          f"[{span.start:g}, {span.end:g}] (run ends at {run.last_step:g}); left out of final_return")
        return finals, span

    def learning_span(self, base_final: float, return_margin: float) -> tuple[Span | None, float]:
        if not math.isfinite(return_margin):
            self.note("no learning window (the baseline does not beat the random policy)")
            return None, math.nan
        target = self.facts.random_return + self.windows.learning_level * (base_final - self.facts.random_return)
        grid, curve = seed_mean_curve([run.histories[EVAL_RETURN] for k, run in self.runs.items()
                                       if k.p == BASELINE_P and EVAL_RETURN in run.histories])
        reached = np.nonzero(curve >= target)[0]
        if reached.size:
            return Span(0.0, float(grid[reached[0]])), target
        self.note(f"the baseline's seed-mean eval curve never reaches {target:.4g}: no learning window")
        return None, target


def ceiling_warning(ceiling: Ceiling, tied: Sequence[float], facts: EnvFacts) -> str:
    """The note of a cap seen in the data (:func:`analysis.criteria.observed_ceiling`)."""
    why = f" ({facts.range_source})" if facts.range_source else ""
    return (f"eval_return: every seed at p = {', '.join(f'{p:g}' for p in tied)} ends at the same best value "
            f"{ceiling.bound:.6g}, and no return range is known{why}: taken as a cap, the ceiling guard is on "
            f"(bound {ceiling.bound:.6g}, a collapse loses at most {ceiling.width:.6g}, down to the random "
            "policy's return or the lowest seed); declare \"return_range\": [low, high] in the study file "
            "if the environment has one")


def analyse_env(
    env_id: str, runs: Mapping[RunKey, SeedRun], facts: EnvFacts, margins: Margins, alpha_per_look: float,
    windows: Windows, notes: list[str], kl_estimate: str = DEFAULT_KL_ESTIMATE, max_seeds: int | None = None,
) -> EnvResult:
    """Verdicts, p*, the per-metric walks and p_different for one environment (``runs``: only its runs)."""
    p_found = sorted({k.p for k in runs}, reverse=True)
    if BASELINE_P not in p_found:
        raise ThresholdError(f"env {env_id!r}: no baseline runs with p = 1; found p = "
                             + ", ".join(f"{p:g}" for p in p_found))
    env_notes: list[str] = []

    def note(text: str) -> None:
        env_notes.append(text)
        notes.append(f"env {env_id!r}: {text}")

    env = _Env(env_id, runs, facts, margins, windows, kl_estimate, note)
    n_seeds = {p: len({k.seed for k in runs if k.p == p}) for p in p_found}
    few = [f"p={p:g}: {n}" for p, n in n_seeds.items() if n < MIN_SEEDS]
    if few:
        note(f"a verdict needs >= {MIN_SEEDS} seeds per side ({', '.join(few)} seed(s)): those comparisons "
             "are insufficient")
    diverged = tuple(DivergedSeed(k.p, k.seed, run.last_step) for k, run in sorted(runs.items())
                     if run.status == STATUS_DIVERGED)
    for d in diverged:
        note(f"p={d.p:g} seed={d.seed} diverged at {d.last_env_steps:g} env_steps: final return counted as "
             f"the random-policy return {facts.random_return:g}; its windows use what it logged before")

    finals, final_span = env.finals()
    base_final = float(np.mean(list(finals[BASELINE_P].values.values()))) if finals[BASELINE_P].values \
        else math.nan
    return_margin = margins.return_margin(base_final, facts.random_return)
    no_return = ""
    if EVAL_RETURN in env.missing:
        no_return = f"{EVAL_RETURN!r} is missing from every run"
    elif not math.isfinite(base_final):
        no_return = "no baseline seed has a final return"
    elif not math.isfinite(return_margin):
        no_return = (f"the baseline's final return {base_final:.4g} does not beat the random policy's "
                     f"{facts.random_return:.4g}: no return margin")
        note(no_return)
    learning, target = env.learning_span(base_final, return_margin)
    spans: dict[str, Span | None] = {"final": final_span,
                                     "tail": Span((1.0 - windows.tail_fraction) * env.budget, env.budget),
                                     "learning": learning}
    ceiling = None
    if facts.return_range is not None and math.isfinite(return_margin):
        low, high = facts.return_range
        ceiling = Ceiling(high, high - low, margins.resolution * return_margin)
        above = [f"p={p:g} seed={seed} ({value:.6g})" for p, sample in finals.items()
                 for seed, value in sorted(sample.values.items()) if value > high + ceiling.tolerance]
        if above:
            note(f"final return above the return range's top {high:g} ({facts.range_source or 'given'}): "
                 + ", ".join(above) + "; the range is wrong for this environment as run")
    elif math.isfinite(return_margin):  # no known range: a cap the seeds show (docs/analysis.md, "Ceilings")
        ceiling, tied = observed_ceiling(finals, margins.resolution * return_margin, facts.random_return)
        if ceiling is not None:
            note(ceiling_warning(ceiling, tied, facts))
    return_spec = CriterionSpec(EVAL_RETURN, "final_return", "final", SCALE_DIFFERENCE, Harm.DECREASE,
                                return_margin, margins.resolution * return_margin if math.isfinite(return_margin)
                                else 0.0, ceiling, no_return)

    # Window values per (window, metric, run), and the structural facts about each window.
    values: dict[tuple[str, str], dict[RunKey, np.ndarray]] = {}
    for window in LEVEL_WINDOWS:
        span = spans[window]
        for metric in (m for m in STABILITY_METRICS if m != EVAL_RETURN):
            per_run = values.setdefault((window, metric), {})
            if span is None:
                continue
            for key, run in runs.items():
                history = run.histories.get(env.source[metric])
                if history is not None:
                    per_run[key] = window_values(history, span)
    return_scale: dict[str, float | None] = {}
    for window in LEVEL_WINDOWS:
        span = spans[window]
        scales = []
        for key, run in runs.items():
            if key.p == BASELINE_P and span is not None:
                rm = run.histories.get(RETURN_MEAN)
                rm_values = window_values(rm, span) if rm is not None else np.zeros(0)
                scales.append(float(np.mean(np.abs(rm_values))) if rm_values.size else math.nan)
        if scales and all(math.isfinite(s) for s in scales):
            return_scale[window] = float(np.mean(scales))
        else:
            return_scale[window] = None
            if span is not None:
                fallback = margins.value_bias_fallback
                note(f"{window} window: a baseline run lacks {RETURN_MEAN!r} there, so the value_bias margin "
                     + (f"is the declared value_bias_fallback {fallback:g}" if fallback is not None
                        else "cannot be formed (declare value_bias_fallback): value_bias criteria not decidable"))

    # Per-seed levels and variabilities, with the resolution floor; the specs of every criterion.
    samples: dict[tuple[str, str, str, float], Sample] = {}
    specs: dict[tuple[str, str, str], CriterionSpec] = {}
    window_notes: dict[tuple[str, str], list[str]] = {}
    for window in LEVEL_WINDOWS:
        span = spans[window]
        for metric in (m for m in STABILITY_METRICS if m != EVAL_RETURN):
            per_run = values[(window, metric)]
            most = max((v.size for v in per_run.values()), default=0)
            why = ""
            if metric in env.missing:
                why = f"{env.source[metric]!r} is missing from every run"
            elif span is None:
                why = f"no {window} window"
            elif most < windows.min_values:
                why = (f"the {window} window holds at most {most} values per seed; a level or variability "
                       f"needs >= {windows.min_values}")
            base_levels = [float(np.mean(v)) for k, v in per_run.items()
                           if k.p == BASELINE_P and v.size >= windows.min_values]
            base_level = float(np.mean(base_levels)) if base_levels else math.nan
            level_margin = margins.level_margin(metric, facts, return_scale[window])
            if not why and not math.isfinite(level_margin):
                level_why = "no value_bias margin (see notes)"
            else:
                level_why = why
            raw_margin = margins.raw_level_margin(metric, facts, return_scale[window], base_level)
            noise_floor = margins.resolution * raw_margin if math.isfinite(raw_margin) and raw_margin > 0 else 0.0
            for key in sorted(runs):
                lvl = samples.setdefault(("level", window, metric, key.p), Sample())
                var = samples.setdefault(("variability", window, metric, key.p), Sample())
                v = per_run.get(key)
                if v is None or why:
                    continue
                where = f"p={key.p:g} seed={key.seed}"
                if v.size < windows.min_values:
                    cause = ("diverged before it" if runs[key].status == STATUS_DIVERGED
                             and runs[key].last_step < span.end else "too few")  # type: ignore[union-attr]
                    window_notes.setdefault((metric, window), []).append(f"{where}: {v.size} ({cause})")
                    continue
                mean = float(np.mean(v))
                if metric in LOG_LEVEL_METRICS:
                    if mean > 0:
                        lvl.values[key.seed] = math.log(mean)
                        lvl.counts.append(int(v.size))
                    else:
                        window_notes.setdefault((metric, window), []).append(
                            f"{where}: level {mean:.3g} <= 0, no log ratio")
                else:
                    lvl.values[key.seed] = mean
                    lvl.counts.append(int(v.size))
                var.values[key.seed] = math.log(max(variability(v), noise_floor, 1e-300))
                var.counts.append(int(v.size))
            scale = (SCALE_RATIO if metric in RATIO_LEVEL_METRICS else
                     SCALE_LOG_RATIO if metric in LOG_LEVEL_METRICS else SCALE_DIFFERENCE)
            if metric in RATIO_LEVEL_METRICS:  # the SD floor is in the metric's own units
                level_floor = margins.resolution * raw_margin if math.isfinite(raw_margin) else 0.0
            else:
                level_floor = margins.resolution * level_margin if math.isfinite(level_margin) else 0.0
            kl_note = (f"judged on {env.source[metric]!r}" if metric == KL and env.source[metric] != KL else "")
            specs[(metric, "level", window)] = CriterionSpec(
                metric, f"level_{window}", window, scale, Harm.BOTH, level_margin, level_floor,
                not_decidable=level_why, note=kl_note)
            specs[(metric, "variability", window)] = CriterionSpec(
                metric, f"variability_{window}", window, SCALE_LOG_RATIO, Harm.INCREASE,
                margins.variability_margin, margins.resolution * margins.variability_margin,
                not_decidable=why, note="; ".join(filter(None, [kl_note, f"noise floor {noise_floor:.3g}"
                                                               if noise_floor else ""])))
    for (metric, window), items in sorted(window_notes.items()):
        note(f"{metric} {window} window: seeds without a value (values in the window, need "
             f">= {windows.min_values}): " + ", ".join(items))

    # Criteria per p.
    p_values = tuple(p for p in p_found if p < BASELINE_P)
    verdicts: dict[tuple[float, str], MetricVerdict] = {}
    for p in p_values:
        for metric in STABILITY_METRICS:
            if metric == EVAL_RETURN:
                results = (judge(return_spec, finals[p], finals[BASELINE_P], alpha_per_look),)
            else:
                results = tuple(judge(specs[(metric, kind, window)], samples[(kind, window, metric, p)],
                                      samples[(kind, window, metric, BASELINE_P)], alpha_per_look)
                                for kind in ("level", "variability") for window in LEVEL_WINDOWS)
            verdicts[(p, metric)] = metric_verdict(metric, p, results)
    verdicts, family = _different_family(p_values, verdicts, alpha_per_look)

    # Fixed-sequence walk down from p = 1: every p >= p* is equivalent at level alpha' without correction,
    # because each test is only looked at once all tests before it have rejected (Maurer et al. 1995).
    rows = {p: combine(verdicts[(p, m)].verdict for m in STABILITY_METRICS) for p in p_values}
    p_star, stop_p = _walk(p_values, rows)
    holm_different = [p for p in p_values if any(c.different_holm for m in STABILITY_METRICS
                                                 for c in verdicts[(p, m)].criteria)]
    raw_different = [p for p in p_values if any(verdicts[(p, m)].verdict is Verdict.DIFFERENT
                                                for m in STABILITY_METRICS)]
    stop_verdict = stop_metric = stop_criterion = None
    non_monotone: tuple[float, ...] = ()
    if stop_p is None:
        stop_reason = (f"every tested p is equivalent on all six metrics (down to p = {p_values[-1]:g})"
                       if p_values else "no p below 1 was tested")
    else:
        row = [verdicts[(stop_p, m)] for m in STABILITY_METRICS]
        stop_verdict = rows[stop_p]
        first = max((v for v in row if v.verdict is stop_verdict),
                    key=lambda v: v.deciding.badness if math.isfinite(v.deciding.badness) else -math.inf)
        stop_metric, stop_criterion = first.metric, first.deciding.name
        others = [f"{v.metric} {v.deciding.name} {v.verdict.value}" for v in row
                  if v.verdict is not Verdict.EQUIVALENT and v is not first]
        stop_reason = (f"p = {stop_p:g}: {stop_metric} {stop_criterion} {stop_verdict.value}"
                       + (f" (also {', '.join(others)})" if others else ""))
        non_monotone = tuple(p for p in p_values if p < stop_p and rows[p] is Verdict.EQUIVALENT)
        if non_monotone:
            note("p = " + ", ".join(f"{p:g}" for p in non_monotone) + f" below the stop at p = {stop_p:g} "
                 "look equivalent on all six metrics (non-monotone); the fixed-sequence walk does not "
                 "claim them")
    values = _criterion_values(p_found, finals, return_spec, samples, specs)
    settle = {key: (is_settleable(design, max_seeds), design) for key, (spec, by_p) in values.items()
              if not spec.not_decidable and math.isfinite(spec.margin)
              for design in [design_seeds(spec, by_p.get(BASELINE_P, np.zeros(0)), alpha_per_look)]}
    p_star_settleable = None
    if max_seeds is not None:
        p_star_settleable = _walk(p_values, _settleable_rows(p_values, verdicts, settle))[0]
    return EnvResult(env_id, p_values, verdicts, p_star, max(holm_different, default=None),
                     max(raw_different, default=None), stop_p, stop_verdict, stop_metric, stop_criterion,
                     stop_reason, non_monotone, n_seeds, facts, env.budget, spans, target, diverged,
                     tuple(env_notes), alpha_per_look, metric_walks(p_values, verdicts), env.kl_estimate, family,
                     max_seeds, criterion_values=values, settle=settle, p_star_settleable=p_star_settleable,
                     seed_values=_seed_values(p_found, finals, return_spec, samples, specs))


def _settleable_rows(p_values: tuple[float, ...], verdicts: Mapping[tuple[float, str], MetricVerdict],
                     settle: Mapping[tuple[str, str], tuple[bool, object]]) -> dict[float, Verdict]:
    """Each p's all-metric verdict on the settleable criteria only: a metric's verdict from its settleable
    criteria (:func:`metric_verdict`), a metric with none left out; no metric left: not decidable."""
    rows = {}
    for p in p_values:
        kept = []
        for m in STABILITY_METRICS:
            criteria = tuple(c for c in verdicts[(p, m)].criteria if settle.get((m, c.name), (False,))[0])
            if criteria:
                kept.append(metric_verdict(m, p, criteria).verdict)
        rows[p] = combine(kept) if kept else Verdict.NOT_DECIDABLE
    return rows


def _seed_values(p_found, finals, return_spec, samples, specs):  # type: ignore[no-untyped-def]
    """(metric, criterion) -> {p: {seed: value}} of every criterion (EnvResult.seed_values)."""
    out = {(EVAL_RETURN, return_spec.name): {p: dict(finals[p].values) for p in p_found}}
    for (metric, kind, window), spec in specs.items():
        out[(metric, spec.name)] = {p: dict(samples[(kind, window, metric, p)].values) for p in p_found
                                    if (kind, window, metric, p) in samples}
    return out


def _criterion_values(p_found, finals, return_spec, samples, specs):  # type: ignore[no-untyped-def]
    """(metric, criterion) -> (spec, {p: per-seed values}) of every criterion (EnvResult.criterion_values)."""
    out = {(EVAL_RETURN, return_spec.name): (return_spec, {p: finals[p].array() for p in p_found})}
    for (metric, kind, window), spec in specs.items():
        out[(metric, spec.name)] = (spec, {p: samples[(kind, window, metric, p)].array() for p in p_found
                                           if (kind, window, metric, p) in samples})
    return out


def analyse(
    runs: Mapping[RunKey, SeedRun],
    facts: Mapping[str, EnvFacts],
    margins: Margins | None = None,
    alpha: float = DEFAULT_ALPHA,
    looks: int = 1,
    windows: Windows | None = None,
    kl_estimate: str = DEFAULT_KL_ESTIMATE,
    max_seeds: int | None = None,
    spending: str = "even",
    look_fractions: Sequence[float] | None = None,
) -> ThresholdAnalysis:
    """Analyse every environment in ``runs`` ((env_id, p, seed) -> SeedRun).

    ``facts``: env_id -> EnvFacts for every environment in runs (analysis.margins.env_facts gives them).
    ``alpha``: error rate of each equivalence claim; ``looks``: planned analyses of a growing seed set
    (each uses alpha / looks, Bonferroni; 1 for a fixed seed list). ``kl_estimate``: which logged KL the
    kl criteria judge (KL_ESTIMATES). ``max_seeds``: the plan's largest seeds per p, to flag seeds-needed
    figures above it. ``spending``: ``even`` (alpha / looks at every look) or ``obf`` (Lan-DeMets
    O'Brien-Fleming, :mod:`analysis.spending`) at ``look_fractions``, the information fraction of every
    look so far, this one last (default: ``looks`` evenly spaced looks ending at 1). Raises ThresholdError for input that cannot be analysed; issues a ThresholdWarning
    (also kept in ``warnings``) for every note.
    """
    margins = margins or Margins()
    windows = windows or Windows()
    if not 0.0 < alpha < 0.5:
        raise ThresholdError(f"alpha must be in (0, 0.5), got {alpha}")
    if isinstance(looks, bool) or not isinstance(looks, int) or looks < 1:
        raise ThresholdError(f"looks must be an integer >= 1 (planned seed waves), got {looks!r}")
    nominal = None
    fractions: tuple[float, ...] = ()
    if spending != "even" or look_fractions is not None:
        fractions = tuple(look_fractions) if look_fractions is not None else _reached_fractions(
            runs, looks, max_seeds)
        try:
            nominal = nominal_levels(fractions, alpha, spending)[-1]
        except SpendingError as err:
            raise ThresholdError(str(err)) from None
        if spending == "even" or fractions == (1.0,):  # one look at full information: nothing to spend
            nominal = None
    if kl_estimate not in KL_ESTIMATES:
        raise ThresholdError(f"kl_estimate must be one of {', '.join(KL_ESTIMATES)}, got {kl_estimate!r}")
    if not runs:
        raise ThresholdError("no runs to analyse")
    for key, run in runs.items():
        if not isinstance(run, SeedRun):
            raise ThresholdError(f"run {key}: expected a SeedRun, got {type(run).__name__}")
    notes: list[str] = []
    envs: dict[str, EnvResult] = {}
    for env_id in sorted({k.env_id for k in runs}):
        if env_id not in facts:
            raise ThresholdError(f"no EnvFacts for env {env_id!r} (facts given for: "
                                 f"{', '.join(sorted(facts)) or 'none'}); analysis.margins.env_facts measures them")
        env_runs = {k: v for k, v in runs.items() if k.env_id == env_id}
        envs[env_id] = analyse_env(env_id, env_runs, facts[env_id], margins,
                                   alpha / looks if nominal is None else nominal, windows, notes, kl_estimate,
                                   max_seeds)
    for text in notes:
        warnings.warn(text, ThresholdWarning, stacklevel=2)
    return ThresholdAnalysis(envs, margins, alpha, looks, windows, tuple(notes), kl_estimate, spending, fractions,
                             nominal)


def _reached_fractions(runs: Mapping[RunKey, SeedRun], looks: int, max_seeds: int | None) -> tuple[float, ...]:
    """The information fractions of the looks so far when none are given: the plan's ``looks`` evenly
    spaced up to ``max_seeds`` seeds per p, kept up to the baseline seeds reached (the most of any
    environment), that count the last look; ``looks`` even fractions ending at 1 without a maximum."""
    if max_seeds is None or looks == 1:
        return tuple((k + 1) / looks for k in range(looks))
    reached = max(len({k.seed for k in runs if k.p == BASELINE_P and k.env_id == e}) for e in {k.env_id for k in runs})
    planned = [max_seeds * (k + 1) / looks for k in range(looks)]
    # Seeds past the plan's maximum (a study extended, then read with its first plan) are the last look's.
    last = min(reached, max_seeds)
    return tuple(n / max_seeds for n in planned if n < last - 1e-9) + (last / max_seeds,)


def open_p(env_result: EnvResult) -> tuple[float, ...]:
    """The p values whose verdict more seeds can still change so that p* moves (descending), for the next
    wave of seeds.

    Every p above the stop is equivalent, and a ``different`` or ``not decidable`` stop is settled (more
    seeds cannot change it), so the only open p is an ``inconclusive`` or ``insufficient`` stop; the
    baseline 1.0 is included whenever any p is open, since it enters every comparison. Empty when p* is
    settled. The analysis keeps its level at the unequal seed counts this gives (Hsu's df).
    """
    if env_result.stop_verdict not in (Verdict.INCONCLUSIVE, Verdict.INSUFFICIENT):
        return ()
    assert env_result.stop_p is not None
    return (BASELINE_P, env_result.stop_p)


__all__ = ["LEVEL_WINDOWS", "analyse", "analyse_env", "different_sequence", "metric_verdict", "metric_walks",
           "open_p"]
