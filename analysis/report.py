"""Threshold report: read a study's threshold-stage runs from MLflow, find p* per environment, write it down.

    python -m study.report [--experiment NAME] [--tracking-uri URI] [--out DIR]
    python -m study.report --archive DIR [--experiment NAME] [--out DIR]

Reads the threshold trial runs (analysis.loader), analyses them (analysis.walk.analyse) and writes into DIR
(default ``reports/<experiment>``) ``report.md``, ``summary.json`` and per environment a curves PNG and a
verdict-grid PNG, and logs them to an analysis MLflow run (tag role=analysis, stage=threshold) nested
under the latest threshold stage run, with p* as metric and tag and the summary table as its
description. A rerun deletes that stage run's previous analysis run(s) once the new one is complete
(those of other stage runs stay). With ``--archive`` the runs are read from a study archive's tables
(records.archive.ArchiveRunSource, any :class:`records.source.RunSource` works) and only the files are
written. The study runner calls ``write_report`` at the end of a threshold
stage; by hand, the margins, alpha, looks, KL estimate and seed maximum are those the stage run recorded
(``AnalysisSettings``). docs/analysis.md has the method.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from analysis.criteria import SCALE_LOG_RATIO, SCALE_RATIO
from analysis.dose import EnvDose, env_dose, metric_at, settleable_p_model
from analysis.schedule import wave_lines
from analysis.dose import env_dict as dose_env_dict
from analysis.loader import (
    LoadedRuns, MlflowRunSource, ReportError, RunSource, analysed_stage, analysis_runs, find_experiment, load_runs,
    recorded_settings, source_settings,
)
from analysis.margins import PARAM_RETURN_RANGE, EnvFacts, MarginError, Margins, env_facts
from analysis.mechanism import (
    B_OVER_T, LAG_METRICS, PER_P_METRICS, SCALE_METRICS, T_OVER_DEFF, Mechanism, Stat, mechanism,
)
from analysis.model import (
    BASELINE_P, DEFAULT_ALPHA, DEFAULT_KL_ESTIMATE, MIN_SEEDS, POWER, SEEDS_CAP, EnvResult, SeedsNeeded,
    ThresholdAnalysis, ThresholdError, ThresholdWarning, Verdict,
)
from analysis.plots import grid_metrics, plot_arms, plot_curves, plot_dose, plot_grid
from analysis.summary import above_max, analysis_summary
from analysis.walk import analyse, open_p
from records import names, store
from trainables.ppo.metrics import EVAL_RETURN, KL, STABILITY_METRICS
from trainables.ppo.presets import PAPER_ENVS


SPENDING = "obf"
"""How the report spends alpha over the plan's looks (analysis.spending): Lan-DeMets O'Brien-Fleming at the
information fractions of the looks the baseline's seeds reached (analysis.walk.analyse derives them)."""


def default_out_dir(experiment: str) -> Path:
    """Where a report goes unless told otherwise: ``reports/<experiment>``."""
    return Path("reports") / file_stem(experiment)


def file_stem(text: str) -> str:
    """A file-name-safe version of an env id or experiment name ("ALE/Pong-v5" -> "ALE_Pong-v5")."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "unnamed"


@dataclass(frozen=True)
class ReportResult:
    """What write_report produced."""

    experiment: str
    p_star: dict[str, float]
    """env_id -> p*."""
    report_path: Path
    figure_paths: tuple[Path, ...]
    analysis_run_id: str
    analysis: ThresholdAnalysis
    summary_path: Path
    replaced_runs: tuple[str, ...] = ()
    """Ids of the earlier analysis runs of the stage that this run replaced (deleted)."""



# -- Markdown ------------------------------------------------------------------------------------------

def readable(x: float | None, digits: int = 4) -> str:
    """A number for reading: ``digits`` significant digits, never an exponent. From 1000 on as a whole
    number (8268, 52800), from 100 000 on in k / M / bn (153k, 1.2M); below 0.001 in positional
    notation (0.0000127); "n/a" for None and NaN, "inf" / "-inf"."""
    if x is None or math.isnan(x):
        return "n/a"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    a = abs(x)
    if a >= 99999.5:
        return _with_unit(x, min(digits, 3))
    if a >= 1000:
        return f"{x:.0f}"
    if a >= 1e-3 or a == 0:
        return f"{x:.{digits}g}"
    return np.format_float_positional(x, precision=min(digits, 3), unique=False, fractional=False, trim="-")


def _fmt(x: float | None) -> str:
    return readable(x)


def steps_text(x: float) -> str:
    """env_steps for reading, 3 significant digits: 48k, 960k, 1.2M (below 1000 as :func:`readable`)."""
    if math.isfinite(x) and abs(x) >= 999.5:
        return _with_unit(x, 3)
    return readable(x, 3)


def _with_unit(x: float, digits: int) -> str:
    """x in k / M / bn, the unit chosen after rounding (999 999 -> 1M, not 1e+03k)."""
    for div, unit in ((1e9, "bn"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= div * (1 - 0.5 * 10 ** -digits):
            return f"{x / div:.{digits}g}{unit}"
    return f"{x:.{digits}g}"


def factor_text(log_value: float) -> str:
    """A log ratio as the factor it stands for: 0.1747 -> 'x1.19'."""
    return "n/a" if not math.isfinite(log_value) else f"x{readable(math.exp(log_value), 3)}"


def effect_parts(c) -> tuple[str, str, str]:  # type: ignore[no-untyped-def]
    """(estimate, interval, margin) of a criterion as the reader takes them: a factor with its interval
    for the ratio scales (x1.19, [x0.94, x1.5], x1.5), a signed difference otherwise."""
    if c.scale in (SCALE_LOG_RATIO, SCALE_RATIO):
        return (factor_text(c.estimate), f"[{factor_text(c.ci_low)}, {factor_text(c.ci_high)}]",
                factor_text(c.margin))
    est = "n/a" if not math.isfinite(c.estimate) else ("+" if c.estimate > 0 else "") + readable(c.estimate, 3)
    return est, f"[{readable(c.ci_low, 3)}, {readable(c.ci_high, 3)}]", readable(c.margin, 3)


def interval_text(env: EnvResult) -> str:
    """Where the threshold lies, ``(p_different, p*]``, and why, in words that match what is controlled."""
    lower = "-" if env.p_different is None else f"{env.p_different:g}"
    why = ["no p < 1 shown equivalent"] if env.p_star >= BASELINE_P else []
    why.append("no p shown different (fixed sequence up from the lowest p)" if env.p_different is None
               else f"p = {env.p_different:g} shown different (fixed sequence up from the lowest p)")
    return f"({lower}, {env.p_star:g}]: {', '.join(why)}"


def per_metric_text(env: EnvResult) -> str:
    """Each metric's own threshold, in one cell: ``kl 0.75, entropy 1, ...``."""
    return ", ".join(f"{m} {w.p_star:g}" for m, w in env.per_metric.items())


def baseline_final(env: EnvResult) -> float:
    """The baseline's mean final return (the mean over p = 1 seeds of the analysis' per-seed final
    return); NaN without one."""
    found = env.criterion_values.get((EVAL_RETURN, "final_return"))
    values = found[1].get(BASELINE_P) if found is not None else None
    return float(np.mean(values)) if values is not None and len(values) else math.nan


def not_learned(env: EnvResult) -> str:
    """Why the study has no p*, when its baseline does not beat the random policy (its mean final return at
    or below the random policy's: nothing was learned that a smaller p could keep, and no return margin
    exists); "" otherwise. The random policy (100 seeded episodes), not the initial policy (one noisy
    evaluation of one network), is the reference, as for the return margin."""
    base = baseline_final(env)
    if math.isfinite(base) and base <= env.facts.random_return:
        return (f"the baseline does not beat the random policy (final return {base:.4g}, random "
                f"{env.facts.random_return:.4g})")
    return ""


def headline(env: EnvResult) -> str:
    """``p* = 0.75``, or ``no p*: <why>`` for a baseline that does not beat random (report and console)."""
    why = not_learned(env)
    return f"no p*: {why}" if why else f"p* = {env.p_star:g}"


def paper_cell(env: EnvResult) -> str:
    """The paper's p* for an environment the paper ran; otherwise says it did not."""
    return f"{env.paper_p_star:g}" if env.env_id in PAPER_ENVS else "n/a (not an environment of the paper)"


def summary_rows(analysis: ThresholdAnalysis) -> list[tuple[str, ...]]:
    """One row per environment for SUMMARY_HEADER."""
    return [(env.env_id, f"{env.p_star:g}" if not not_learned(env) else "none: " + not_learned(env),
             interval_text(env), per_metric_text(env), env.stop_reason, paper_cell(env))
            for env in analysis.envs.values()]


SUMMARY_HEADER = ("env", "p* (all metrics)", "threshold interval", "each metric's own threshold", "stop reason",
                  "paper's p*")


def summary_table(analysis: ThresholdAnalysis) -> list[str]:
    """The summary table as Markdown lines (report.md and the analysis run's description)."""
    return ([f"| {' | '.join(SUMMARY_HEADER)} |", "|" + "---|" * len(SUMMARY_HEADER)]
            + [f"| {' | '.join(row)} |" for row in summary_rows(analysis)])


def per_metric_table(env: EnvResult) -> list[str]:
    """Each metric's own walk, with its stop reason and its verdict at the paper's p."""
    if env.env_id not in PAPER_ENVS:  # no paper's p* to compare with
        lines = ["| metric | own threshold | stop |", "|---|---|---|"]
        return lines + [f"| {metric} | {walk.p_star:g} | {walk.stop_reason} |" for metric, walk in env.per_metric.items()]
    paper = next((p for p in env.p_values if math.isclose(p, env.paper_p_star)), None)
    lines = ["| metric | own threshold | stop | verdict at the paper's p = "
             f"{env.paper_p_star:g} |", "|---|---|---|---|"]
    for metric, walk in env.per_metric.items():
        at_paper = "not tested" if paper is None else env.verdicts[(paper, metric)].verdict.value
        lines.append(f"| {metric} | {walk.p_star:g} | {walk.stop_reason} | {at_paper} |")
    return lines


def method_lines(analysis: ThresholdAnalysis) -> list[str]:
    """The method section, generated from the margins, alpha, windows and KL estimate actually used."""
    m, w = analysis.margins, analysis.windows
    fallback = ("none declared: value_bias is not decidable where return_mean is missing"
                if m.value_bias_fallback is None else f"{m.value_bias_fallback:g} (absolute)")
    looks = (f"{analysis.looks} planned looks (seed waves): Bonferroni split, alpha / looks = "
             f"{analysis.alpha:g} / {analysis.looks} = {analysis.alpha_per_look:.4g} per look"
             if analysis.looks > 1 else "1 look (a fixed seed list): alpha is not split")
    if analysis.nominal_alpha is not None:
        looks = ("Lan-DeMets O'Brien-Fleming spending over the looks at information fractions "
                 + ", ".join(f"{t:.3g}" for t in analysis.look_fractions)
                 + f": this look's one-sided level is {analysis.alpha_per_look:.4g}")
    kl_line = (f"The kl criteria judge `{analysis.kl_estimate}` (old vs new policy over the whole rollout after "
               "the update); the paper's in-update `kl` is shown, not judged: it falls with the number of "
               "optimizer steps, so a method that takes fewer steps shows a lower kl for that reason alone."
               if analysis.kl_estimate != KL else
               "The kl criteria judge the paper's in-update `kl` (chosen by the study; it depends on the "
               "number of optimizer steps).")
    return [
        "## Method", "",
        f"- Per seed: final return = mean of the evaluations (each point of the `eval_return` history is one "
        f"evaluation) in the last {w.final_fraction:.0%} of training; a diverged seed counts as the random "
        "policy's return. For kl, entropy, explained_variance, value_bias and critic_loss, on two windows: "
        "level = window mean, variability = log of std(diff(x)) / sqrt(2), at least "
        f"{m.resolution:g} x the metric's level margin (a constant series is a value). A seed with fewer "
        f"than {w.min_values} values in a window has no value there. " + kl_line,
        f"- Windows: tail = last {w.tail_fraction:.0%} of training; learning = first update to where the "
        f"baseline's seed-mean eval curve first reaches random + {w.learning_level:g} x (baseline final "
        "return - random). Their env_steps are stated per environment below.",
        f"- Each criterion: a t interval of (seed mean at p) - (seed mean at p = 1) at level "
        f"{analysis.ci_level:.4g} (two one-sided tests at {analysis.alpha_per_look:.4g}), each side's SD at "
        f"least {m.resolution:g} x the margin, Welch df for equal seed counts and min(n) - 1 for unequal "
        "ones; kl as Fieller's interval of the ratio of mean levels (every seed counts, at or below 0 "
        "too), critic_loss as the ratio of geometric means. Where the environment has a return bound "
        "(CartPole's 500; declared by the study, inferred from a time limit and a bounded per-step reward, "
        "or, with none known, a best value every seed of a p ends at), the final return's lower end is also "
        "bounded by the ceiling guard: the exact "
        "(Clopper-Pearson) bound on how many more seeds than seen may fall below the bound, each losing "
        "the whole range. Equivalent if the interval lies inside the margin, different (unadjusted) if "
        f"it lies beyond it, inconclusive otherwise, insufficient with fewer than {MIN_SEEDS} seeds on a "
        "side, not decidable where no number of seeds can settle it (no window, a window too short for "
        "the statistic, no margin). Return and variability are one-sided.",
        f"- Error rate: alpha = {analysis.alpha:g}; {looks}.",
        "- A metric takes the most serious verdict of its decidable criteria: different > insufficient > "
        "inconclusive > not decidable > equivalent. p* = the last p of the walk down from p = 1 that is "
        "equivalent on all six metrics (fixed-sequence: 'every p >= p* is equivalent' holds at alpha' "
        "without further correction). Each metric's own threshold is the same walk on that metric alone "
        "(each holds at alpha' on its own, not jointly). p_different = the largest p with a criterion "
        "shown different by each criterion's fixed sequence from the lowest p upward (a criterion moves "
        "up only while the lower p was shown different), the sequences sharing alpha' Holm-style "
        "(family-wise alpha'); with p*, the threshold lies in (p_different, p*] with probability at least 1 - 2 alpha'.",
        f"- Seeds needed (inconclusive criteria), seeds per side for {POWER:.0%} power at the observed SDs: "
        "plug-in (if the observed estimate is the true difference) and design (if the true difference is "
        "0; with a return bound, at least the seeds the ceiling guard needs); a design figure above the "
        "plan's seed maximum is flagged.",
        "",
        "| metric | criterion | margin (declared) |", "|---|---|---|",
        f"| eval_return | final_return (a drop hurts) | {m.eval_return:g} x (baseline final return - random "
        "return) |",
        f"| kl | level (ratio of means, Fieller) | factor {m.kl:g} either way |",
        f"| critic_loss | level (ratio of geometric means) | factor {m.critic_loss:g} either way |",
        f"| entropy | level (difference) | {m.entropy:g} nats x action dimensions |",
        f"| explained_variance | level (difference) | {m.explained_variance:g} |",
        f"| value_bias | level (difference) | {m.value_bias:g} x baseline's mean abs(return_mean) in the window; "
        f"fallback: {fallback} |",
        f"| all five above | variability (ratio, an increase hurts) | factor {m.variability:g} |",
        f"| all | resolution | {m.resolution:g} x each margin |",
        "",
    ]


def _needed(env: EnvResult, c) -> str:  # type: ignore[no-untyped-def]
    """'plug-in / design' seeds needed per side (n/a: more than the cap, or never), flagged where the
    design figure is above the plan's maximum."""
    if c.seeds_needed is None:
        return ""
    plug, design = seeds_text(c.seeds_needed), seeds_text(c.seeds_design)
    flag = f", above the plan's maximum of {env.max_seeds}" if above_max(c.seeds_design, env.max_seeds) else ""
    return f"{plug} / {design}{flag}"


def seeds_text(needed: SeedsNeeded | None) -> str:
    """A seeds-needed figure in words: the number; ``>100`` beyond the cap of seeds looked at; ``never
    (why)`` where no number settles it; ``-`` without a figure."""
    if needed is None:
        return "-"
    if needed.n is not None:
        return str(needed.n)
    if needed.note.startswith("more than") or "more than the cap" in needed.note:
        return f">{SEEDS_CAP}"
    return f"never ({needed.note})"


def _criteria_table(env: EnvResult) -> list[str]:
    """Every criterion of every p, ratios as factors (x1.19 [x0.94, x1.5] against x1.5)."""
    lines = ["| p | metric | criterion | verdict | estimate | CI | margin | seeds (p / 1) | seeds needed "
             "(plug-in / design) | values per seed (p; 1) | note |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in env.p_values:
        for metric in grid_metrics(env):
            v = env.verdicts[(p, metric)]
            for c in v.criteria:
                mark = " (deciding)" if c is v.deciding and len(v.criteria) > 1 else ""
                verdict = c.verdict.value + (" (adjusted)" if c.different_holm else
                                             " (unadjusted)" if c.verdict == Verdict.DIFFERENT else "")
                note = c.note.replace("|", "/") if c.note else ""
                est, ci, margin = effect_parts(c)
                lines.append(
                    f"| {p:g} | {metric} | {c.name}{mark} | {verdict} "
                    f"| {est} | {ci} | {margin} "
                    f"| {c.n_p} / {c.n_baseline} | {_needed(env, c)} "
                    f"| {c.values_p[0]}-{c.values_p[1]}; {c.values_baseline[0]}-{c.values_baseline[1]} | {note} |")
    return lines + ["", NA_LEGEND]


NA_LEGEND = ("n/a: no number exists there: an estimate or interval of an insufficient or not decidable "
             "criterion, or a margin that cannot be formed (its note says why); seeds needed: "
             f">{SEEDS_CAP} is beyond the {SEEDS_CAP} seeds per side looked at, never (why) that no number settles it.")


# -- the first paragraph, in plain words -----------------------------------------------------------------

_WORDS = ("no", "one", "two", "three", "four", "five", "six")


def _count(n: int, what: str) -> str:
    return f"{_WORDS[n] if n < len(_WORDS) else n} {what}{'' if n == 1 else 's'}"


def effect_words(c) -> str:  # type: ignore[no-untyped-def]
    """A criterion's estimate, interval and margin in words: 'about x1.19 [0.94, 1.5] against a factor
    1.5', 'a change of +0.078 [-0.019, 0.18] against 0.15 either way', 'a drop of 12 [...] against 318'."""
    if c.scale in (SCALE_LOG_RATIO, SCALE_RATIO):
        if not math.isfinite(c.estimate):
            return f"no ratio estimate (a level at or below 0) against a factor {readable(math.exp(c.margin), 3)}"
        lo, hi = (readable(math.exp(v), 3) if math.isfinite(v) else ("0" if v < 0 else "inf")
                  for v in (c.ci_low, c.ci_high))
        what = "variability " if c.name.startswith("variability") else ""
        return (f"{what}about x{readable(math.exp(c.estimate), 3)} [{lo}, {hi}] against a factor "
                f"{readable(math.exp(c.margin), 3)}" + (" (an increase hurts)" if c.harm.value == "increase" else ""))
    est, ci, margin = effect_parts(c)
    side = {"decrease": f"a drop of at most {margin}", "increase": f"a rise of at most {margin}"}.get(
        c.harm.value, f"{margin} either way")
    return f"{est} {ci} against {side}"


def _seeds_text(n_p: int, n_1: int, p: float) -> str:
    return f"{n_p} seeds per side" if n_p == n_1 else f"{n_p} seeds at p = {p:g} and {n_1} at p = 1"


def _cost(env: EnvResult, open_: Sequence) -> str:  # type: ignore[type-arg]
    """What settling the open criteria would cost: seeds per side (plug-in, the observed difference taken
    as true), the runs beyond those done and their env_steps; or why no seed count is given."""
    needed = [c.seeds_needed.n if c.seeds_needed is not None else None for c in open_]
    if not needed or any(n is None for n in needed):
        design = [c.seeds_design.n for c in open_ if c.seeds_design is not None and c.seeds_design.n is not None]
        return ("no seed count up to the cap settles it at the observed difference"
                + (f" (if the true difference were 0, {max(design)} seeds per side would)" if design else ""))
    n = max(needed)
    have_p, have_1 = max(c.n_p for c in open_), max(c.n_baseline for c in open_)
    more = max(0, n - have_p) + max(0, n - have_1)
    if more == 0:
        return f"{n} seeds per side would settle it at the observed difference"
    flag = (f", above the plan's maximum of {env.max_seeds}" if env.max_seeds is not None and n > env.max_seeds
            else "")
    return (f"about {n} seeds per side would settle it if the observed difference is the true one{flag}: "
            f"{more} more runs of {steps_text(env.budget)} env_steps, {steps_text(more * env.budget)} env_steps "
            "in all")


CRITERION_WORDS = {"final_return": "final return", "level_tail": "tail level", "level_learning": "learning level",
                   "variability_tail": "tail variability", "variability_learning": "learning variability"}
"""Criterion names as the first paragraph says them."""


def _criterion_words(name: str) -> str:
    return CRITERION_WORDS.get(name, name)


def plain_paragraph(env: EnvResult) -> str:
    """One environment's answer in plain words: what is settled, at which p, by how much, what stays open
    and what settling it would cost. The baseline p = 1 is never called open (it is the reference; more
    seeds of an open p also go to it)."""
    head = f"**{env.env_id}**: "
    if not env.p_values:
        return head + "no p below 1 was tested."
    lowest = min(env.p_values)
    if env.p_star < BASELINE_P:
        settled = (f"settled: every tested p from 1 down to p* = {env.p_star:g} is equivalent to p = 1 on all six "
                   "metrics")
    else:
        settled = "nothing below p = 1 is settled yet"
    if env.stop_p is None:
        return (head + f"{settled}, down to the lowest tested p "
                f"({_seeds_text(env.n_seeds.get(lowest, 0), env.n_seeds.get(BASELINE_P, 0), lowest)}); the "
                "threshold, if any, lies below it.")
    verdicts = {m: env.verdicts[(env.stop_p, m)] for m in STABILITY_METRICS if (env.stop_p, m) in env.verdicts}
    equivalent = [m for m, v in verdicts.items() if v.verdict == Verdict.EQUIVALENT]
    others = [v for v in verdicts.values() if v.verdict != Verdict.EQUIVALENT]
    n_p, n_1 = env.n_seeds.get(env.stop_p, 0), env.n_seeds.get(BASELINE_P, 0)
    at = (f"At p = {env.stop_p:g}, {_count(len(equivalent), 'metric')} "
          f"{'is' if len(equivalent) == 1 else 'are'} equivalent with {_seeds_text(n_p, n_1, env.stop_p)}; ")
    at += "; ".join(f"{v.metric}'s {_criterion_words(v.deciding.name)} is {v.verdict.value}"
                    + (" (without adjustment only)" if v.verdict == Verdict.DIFFERENT
                       and not v.deciding.different_holm else "")
                    + f", {effect_words(v.deciding)}" for v in others) + "."
    if env.p_different is not None:
        bounds = f" The threshold lies in ({env.p_different:g}, {env.p_star:g}]."
    elif env.p_star < BASELINE_P:
        bounds = f" No p is shown different after adjustment: the threshold lies at or below {env.p_star:g}."
    else:
        bounds = ""
    if env.stop_verdict in (Verdict.INCONCLUSIVE, Verdict.INSUFFICIENT):
        open_ = [v.deciding for v in others if v.verdict in (Verdict.INCONCLUSIVE, Verdict.INSUFFICIENT)]
        opened = [p for p in open_p(env) if p < BASELINE_P]
        tail = (f" Open: p = {', '.join(f'{p:g}' for p in opened)}, where more seeds (there and at p = 1) can "
                f"move p*; {_cost(env, open_)}.")
        return head + f"{settled}. {at}{bounds}{tail}"
    return head + f"{settled}. {at} More seeds cannot change this.{bounds}"


def plain_lines(analysis: ThresholdAnalysis) -> list[str]:
    """The report's first part: one plain paragraph per environment (:func:`plain_paragraph`)."""
    lines = ["## In short", ""]
    for env in analysis.envs.values():
        lines += [plain_paragraph(env), ""]
    return lines


def open_lines(env: EnvResult) -> list[str]:
    """What stays open at the stop p: each inconclusive or insufficient criterion with its seeds needed."""
    if env.stop_p is None or env.stop_verdict not in (Verdict.INCONCLUSIVE, Verdict.INSUFFICIENT):
        return []
    lines = []
    for metric in STABILITY_METRICS:
        for c in env.verdicts[(env.stop_p, metric)].criteria:
            if c.verdict in (Verdict.INCONCLUSIVE, Verdict.INSUFFICIENT):
                lines.append(f"  - {metric} {c.name} {c.verdict.value} ({effect_words(c)})"
                             + (f": seeds per side needed (plug-in / design) {_needed(env, c)}"
                                if c.seeds_needed is not None else f" ({c.note})" if c.note else ""))
    return lines


def _cell(stat: Stat) -> str:
    """'mean [low, high]' over seeds; seeds at +inf (noise scale too large to measure) are said so."""
    text = f"{_fmt(stat.mean)} [{_fmt(stat.low)}, {_fmt(stat.high)}]"
    return text + (f" ({stat.infinite} seed(s) +inf)" if stat.infinite else "")


def mechanism_at_baseline(env: EnvResult, mech: Mechanism, level: float) -> list[str]:
    """The paper's mechanism at p = 1 beside the answer: the lag-k cosine curve of single-transition
    policy gradients, the noise scale from random minibatches and from contiguous blocks, the design
    effect and what a rollout is worth in independent transitions. Empty when not logged."""
    at = mech.at_baseline
    lags = [m for m in LAG_METRICS if m in at]
    scales = [m for m in SCALE_METRICS if m in at]
    if not (lags or scales):
        return []
    seeds = max(s.seeds for s in at.values())
    lines = ["### Mechanism at p = 1 (not judged)", "",
             f"Beside p* = {env.p_star:g} and each metric's own threshold ({per_metric_text(env)}). Tail window, "
             f"seed mean [{level * 100:.3g}% t interval] over {seeds} seed(s); noise scales and the design effect "
             "as ratios of tail means (every update counted).", ""]
    if lags:
        lines += ["Mean cosine of single-transition policy gradients k rollout steps apart (the paper's "
                  "temporal collinearity), and between random pairs:", "",
                  "| " + " | ".join(m.replace("grad_cosine_", "") for m in lags) + " |", "|" + "---|" * len(lags),
                  "| " + " | ".join(_cell(at[m]) for m in lags) + " |", ""]
    if scales:
        ratios = mech.rollout_steps is not None
        lines += ["| " + " | ".join(scales) + (" | B_simple / T | T / design effect |" if ratios else " |"),
                  "|" + "---|" * (len(scales) + (2 if ratios else 0))]
        row = [_cell(at[m]) for m in scales]
        if ratios:
            row += [_cell(at[m]) if m in at else "-" for m in (B_OVER_T, T_OVER_DEFF)]
        lines += ["| " + " | ".join(row) + " |", ""]
        if not ratios:
            lines += ["(no rollout_steps param on the p = 1 runs: no B_simple / T)", ""]
    return lines


def mechanism_lines(env: EnvResult, mech: Mechanism, level: float) -> list[str]:
    """Mechanism inputs (not judged): the mechanism at p = 1 (:func:`mechanism_at_baseline`), the tail
    levels per p of the KL estimate not judged, entropy_squashed and the main gradient diagnostics, and
    each control arm's final return beside subsample's. Empty when none is present."""
    lines = mechanism_at_baseline(env, mech, level)
    present = [m for m in PER_P_METRICS if any(m in row for row in mech.per_p.values())]
    if present:
        lines += ["### Mechanism inputs per p (not judged)", "",
                  f"Tail window, seed mean [{level * 100:.3g}% t interval]; noise scales and the design effect as ratios "
                  "of tail means."
                  + (f" `{KL}` is the paper's in-update estimate, which depends on the number of optimizer steps "
                     f"(the kl criteria judge `{env.kl_estimate}`)." if KL in present else ""), "",
                  "| p | " + " | ".join(present) + " |", "|---|" + "---|" * len(present)]
        for p, row in mech.per_p.items():
            lines.append(f"| {p:g} | " + " | ".join(_cell(row[m]) for m in present) + " |")
        lines.append("")
    if mech.arms:
        names_ = sorted({n for row in mech.arms.values() for n in row} - {"subsample"})
        lines += ["### Control arms", "",
                  f"Final return per seed (as in the analysis), seed mean [{level * 100:.3g}% t interval] (seeds). "
                  "subsample vs resampled: data reuse across epochs; resampled vs steps_matched: minibatch size "
                  "(docs/method.md).", "",
                  "| p | subsample | " + " | ".join(names_) + " |", "|---|---|" + "---|" * len(names_)]
        for p, row in mech.arms.items():
            cells = [f"{_cell(row[n])} ({row[n].seeds})" if n in row else "-" for n in ("subsample", *names_)]
            lines.append(f"| {p:g} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def env_mechanisms(analysis: ThresholdAnalysis, loaded: LoadedRuns) -> dict[str, Mechanism]:
    """Each environment's mechanism numbers (analysis.mechanism), from its compared and control runs."""
    out = {}
    for env in analysis.envs.values():
        env_runs = {k: r for k, r in loaded.runs.items() if k.env_id == env.env_id}
        env_arms = {name: {k: r for k, r in group.items() if k.env_id == env.env_id}
                    for name, group in loaded.arms.items()}
        env_arms = {name: group for name, group in env_arms.items() if group}
        out[env.env_id] = mechanism(env, env_runs, env_arms, loaded.rollout_steps.get(env.env_id), analysis.ci_level)
    return out


def range_text(facts: EnvFacts) -> str:
    """The return range and where it comes from, or why none is known (the ceiling guard's input)."""
    if facts.return_range is None:
        why = f" ({facts.range_source})" if facts.range_source else ""
        return (f"no return range known{why}: the ceiling guard is on only where every seed of a p ends at "
                "the same best value (see notes)")
    low, high = facts.return_range
    source = {"table": "the reward structure, table in analysis/margins.py",
              "declared": "declared by the study"}.get(facts.range_source, facts.range_source or "given")
    return f"return range {low:g} to {high:g} ({source}; ceiling guard on)"


def render_markdown(
    experiment: str, analysis: ThresholdAnalysis, figures: Mapping[str, tuple[Path, Path]], out_dir: Path,
    loaded: LoadedRuns, mechanisms: Mapping[str, Mechanism] | None = None,
    doses: Mapping[str, EnvDose] | None = None, dose_figures: Mapping[str, Path] | None = None,
    budget_stop: str | None = None, arm_figures: Mapping[str, Path | None] | None = None,
    waves: Sequence[str] = (),
) -> str:
    """report.md text; figures: env_id -> (curves PNG, grid PNG), embedded relative to out_dir; doses:
    env_id -> its dose-response answer (:mod:`analysis.dose`), with its figure; budget_stop: why the
    stage stopped adding waves at its budget (the stage run's ``names.TAG_BUDGET``), if it did;
    arm_figures: env_id -> the control arms' curves (None: no control arm); waves: the "Waves" part's
    lines (:func:`analysis.schedule.wave_lines`; none: no part). The first part says each answer in plain
    words (:func:`plain_lines`); every criterion is in its own file per environment (:func:`criteria_text`)."""
    if mechanisms is None:
        mechanisms = env_mechanisms(analysis, loaded)
    lines = [f"# Threshold report: {experiment}", "",
             "p* is the lowest subsampling fraction p such that it and every larger tested p are shown "
             "equivalent to p = 1 on all six stability metrics; each metric's own threshold is the same "
             "walk on that metric alone. The threshold lies in (p_different, p*], p_different being shown "
             "different by fixed sequences from the lowest p upward. 'inconclusive' and 'insufficient' mean more seeds are "
             "needed, 'not decidable' that no number of seeds can settle it; neither means 'agrees'. "
             f"The kl criteria judge `{analysis.kl_estimate}`.", ""]
    lines += summary_table(analysis) + [""]
    lines = lines[:2] + plain_lines(analysis) + lines[2:]
    for env in analysis.envs.values():
        lines += [f"### {env.env_id}: each metric on its own", ""] + per_metric_table(env) + [""]
    lines += method_lines(analysis)
    for env in analysis.envs.values():
        curves, grid = figures[env.env_id][:2]
        arms_figure = (arm_figures or {}).get(env.env_id)
        seeds = ", ".join(f"p={p:g}: {n}" for p, n in sorted(env.n_seeds.items(), reverse=True))
        spans = []
        for name in ("final", "tail", "learning"):
            span = env.windows.get(name)
            spans.append(f"{name} [{steps_text(span.start)}, {steps_text(span.end)}]" if span is not None
                         else f"{name}: none")
        source = ("from the table in analysis/margins.py" if env.facts.source == "table"
                  else "measured at report time (100 seeded episodes of uniform random actions)")
        bound = range_text(env.facts)
        opened = open_p(env)
        lines += [f"## {env.env_id}", "",
                  (f"- {headline(env)}, the threshold in {interval_text(env)}" if not not_learned(env) else
                   f"- {headline(env)}: every p is compared with a baseline that learned nothing; the walk's "
                   f"{env.p_star:g} (threshold in {interval_text(env)}) means nothing here")
                  + (f"; the paper's p* {env.paper_p_star:g}" if env.env_id in PAPER_ENVS else "")
                  + f"; stop: {env.stop_reason}",
                  "- p shown different without adjustment: "
                  + ("none" if env.p_different_unadjusted is None else f"largest {env.p_different_unadjusted:g}")
                  + f" (adjusted family: {env.holm_family} tests in fixed sequences from the lowest p up)",
                  f"- seeds per p: {seeds}; budget {steps_text(env.budget)} env_steps per run"
                  + (f"; plan's maximum {env.max_seeds} seeds per p" if env.max_seeds else ""),
                  f"- windows (env_steps): {'; '.join(spans)}; learning target return "
                  + (_fmt(env.learning_target) if math.isfinite(env.learning_target) else
                     "none (the baseline does not beat the random policy: no learning window)"),
                  f"- random-policy return {env.facts.random_return:g} ({source}); {bound}; action dimensions "
                  f"{env.facts.action_dims}",
                  "- non-monotone: " + (", ".join(f"p = {p:g}" for p in env.non_monotone) +
                                        " look equivalent below the stop" if env.non_monotone else "none"),
                  "- open p (more seeds there, and at p = 1, can change p*): "
                  + (", ".join(f"{p:g}" for p in opened if p < BASELINE_P) or "none"),
                  *open_lines(env),
                  *([f"- budget: {budget_stop} (the threshold stage's budget stopped the waves)"]
                    if budget_stop else []),
                  "- diverged seeds: " + (", ".join(f"p={d.p:g} seed {d.seed} (at {d.last_env_steps:g})"
                                                    for d in env.diverged) or "none"),
                  f"- every criterion of every p: [{criteria_name(env.env_id)}]({criteria_name(env.env_id)})",
                  "", f"![curves]({curves.relative_to(out_dir).as_posix()})", "",
                  f"![verdicts]({grid.relative_to(out_dir).as_posix()})", ""]
        if doses is not None and env.env_id in doses:
            lines += dose_lines(env, doses[env.env_id], out_dir,
                                (dose_figures or {}).get(env.env_id))
        lines += mechanism_lines(env, mechanisms[env.env_id], analysis.ci_level)
        if arms_figure is not None:
            lines += [f"![control arms]({arms_figure.relative_to(out_dir).as_posix()})", ""]
    if waves:
        lines += ["## Waves", "", "Why each wave after the first went where it did (`analysis.schedule`, recorded "
                  "on the stage run as it chose):", "", *waves, ""]
    if loaded.left_out:
        lines += ["## Runs left out by status", ""] + [f"- {w}" for w in loaded.left_out] + [""]
    if loaded.notes or analysis.warnings:
        lines += ["## Notes", ""] + [f"- {w}" for w in (*loaded.notes, *analysis.warnings)] + [""]
    return "\n".join(lines)


def dose_lines(env: EnvResult, dose: EnvDose, out_dir: Path, figure: Path | None) -> list[str]:
    """The dose-response section of one environment: the model-based answer beside the pairwise one."""
    d_paper = round(BASELINE_P - env.paper_p_star, 12)
    settle_p = settleable_p_model(dose, env.settle)
    lines = ["### Dose-response (model-based, beside the pairwise walk)", "",
             f"- located (all metrics): p_model = {_fmt(dose.p_model)}"
             + (f" ({dose.metric})" if dose.metric else "")
             + f"; on the settleable criteria {_fmt(settle_p)}; model-free (pairwise): {interval_text(env)}",
             f"- pairwise p* on the settleable criteria: {_fmt(env.p_star_settleable)}, on all: {env.p_star:g}; "
             "not settleable at the plan's maximum: "
             + (", ".join(f"{m} {c} ({'>100' if d.n is None else d.n} seeds)"
                          for (m, c), (ok, d) in sorted(env.settle.items()) if not ok) or "none"),
             "",
             f"| metric | p_model (criterion) | crossing p [interval] | model-based different | pairwise own p* "
             f"| at p = {env.paper_p_star:g}: model / pairwise |",
             "|---|---|---|---|---|---|"]
    for m, md in dose.per_metric.items():
        r = next((c for c in md.criteria if c.criterion == md.criterion), None)
        if r is None or r.crossing is None:
            cross = "none up to the lowest p"
        else:
            lo, hi = r.crossing_interval
            cross = (f"{BASELINE_P - r.crossing:.3g} [{'<' + f'{BASELINE_P - dose_max(r):.3g}' if hi is None else f'{BASELINE_P - hi:.3g}'}"
                     f", {'-' if lo is None else f'{BASELINE_P - lo:.3g}'}]")
        model_at = metric_at(md, d_paper)
        pair_at = env.verdicts.get((env.paper_p_star, m))
        walk = env.per_metric.get(m)
        lines.append(f"| {m} | {_fmt(md.p_model)} ({md.criterion or 'none decidable'}) | {cross} | "
                     f"{_fmt(md.p_different)} | {walk.p_star:g} | "
                     f"{model_at.value if model_at else 'n/a'} / {pair_at.verdict.value if pair_at else 'n/a'} |"
                     if walk else f"| {m} | {_fmt(md.p_model)} | {cross} | {_fmt(md.p_different)} | n/a | n/a |")
    lines += ["", "n/a: no value: no decidable criterion to fit, or a metric without a pairwise verdict at that p.", ""]
    if figure is not None:
        lines += [f"![dose-response]({figure.relative_to(out_dir).as_posix()})", ""]
    return lines


def dose_max(r) -> float:  # type: ignore[no-untyped-def]
    """The largest tested drop of a dose-response result."""
    return max(r.doses) if r.doses else 0.0


def criteria_name(env_id: str) -> str:
    """The file holding every criterion of an environment, beside report.md."""
    return f"{file_stem(env_id)}_criteria.md"


def criteria_text(experiment: str, env: EnvResult) -> str:
    """``<env>_criteria.md``: every criterion of every p with its verdict, estimate (ratios as factors),
    interval, margin, seeds and seeds needed (the table report.md links to)."""
    return "\n".join([
        f"# {env.env_id}: every criterion ({experiment})", "",
        "Against p = 1. Ratios (kl, critic_loss, every variability) as factors: x1.19 [x0.94, x1.5] against "
        "x1.5 means the estimate is 1.19 times the baseline's, the interval 0.94 to 1.5 times, the margin a "
        "factor 1.5. 'different (adjusted)' holds after the Holm correction of the fixed sequences, "
        "'different (unadjusted)' only without it. The method is in [report.md](report.md).", "",
        *_criteria_table(env), ""])


_RELATIVE_LINK = re.compile(r"(!?)\[([^\]]*)\]\(([A-Za-z0-9_.][^()\s:#]*)\)")


def mlflow_links(text: str, experiment_id: str, run_id: str) -> str:
    """report.md as the MLflow UI's artifact view can use it: every relative link or image (``[x](f.md)``,
    ``![curves](Hopper-v5_curves.png)``) becomes a link to that artifact of the run
    (``#/experiments/<id>/runs/<run id>/artifacts/<file>``, ``records.store.ui_artifact_fragment``, which opens it in
    the UI: a PNG shown, a Markdown file rendered). The UI shows an image only from an absolute http(s)
    URL, which a report cannot know (the host and port are the reader's), and writes a relative one as
    literal text; so each figure is a link there. Links with a scheme or a fragment are left alone."""
    def sub(match: re.Match[str]) -> str:
        bang, label, target = match.groups()
        href = store.ui_artifact_fragment(experiment_id, run_id, target)
        return f"[{label or target}: open {target}]({href})" if bang else f"[{label}]({href})"

    return _RELATIVE_LINK.sub(sub, text)


# -- the report ----------------------------------------------------------------------------------------

def stage_env(params: Mapping[str, str]) -> dict[str, object]:
    """How the threshold stage run made its environment, as :func:`analysis.margins.env_facts` takes it:
    its ``env_kwargs`` and ``env_module`` params (as the study recorded them) and the declared
    ``return_range`` (PARAM_RETURN_RANGE); the ones it does not record are left out."""
    import ast

    out: dict[str, object] = {}
    try:
        if params.get("env_kwargs"):
            out["env_kwargs"] = ast.literal_eval(params["env_kwargs"])
        if params.get("env_module"):
            out["env_module"] = params["env_module"]
        if params.get(PARAM_RETURN_RANGE):
            low, high = json.loads(params[PARAM_RETURN_RANGE])
            out["return_range"] = (float(low), float(high))
    except (ValueError, SyntaxError, TypeError) as exc:
        raise ReportError(f"the threshold stage run's environment params cannot be read: {exc}") from None
    return out


def write_files(
    source: RunSource, out_dir: Path, margins: Margins | None = None, alpha: float = DEFAULT_ALPHA, looks: int = 1,
    facts: Mapping[str, EnvFacts] | None = None, kl_estimate: str = DEFAULT_KL_ESTIMATE,
    max_seeds: int | None = None,
) -> tuple[ThresholdAnalysis, Path, Path, tuple[Path, ...]]:
    """Analyse the source's threshold-stage runs and write report.md, summary.json and the figures into
    ``out_dir``: (analysis, report path, summary path, figure paths). Loader notes are issued as
    ThresholdWarnings."""
    stage = analysed_stage(source)
    loaded = load_runs(source, stage.run_id if stage is not None else None)
    for text in (*loaded.left_out, *loaded.notes):
        warnings.warn(text, ThresholdWarning, stacklevel=3)
    env_ids = sorted({k.env_id for k in loaded.runs})
    given = dict(facts or {})
    made = stage_env(stage.params if stage is not None else {})
    used_facts = {e: given[e] if e in given else env_facts(e, **made) for e in env_ids}
    analysis = analyse(loaded.runs, used_facts, margins, alpha, looks, kl_estimate=kl_estimate, max_seeds=max_seeds,
                       spending=SPENDING)
    doses = {env_id: env_dose(env_id, env.criterion_values, analysis.alpha_per_look, STABILITY_METRICS)
             for env_id, env in analysis.envs.items()}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures: dict[str, tuple[Path, Path]] = {}
    arm_figures: dict[str, Path | None] = {}
    for env_id, env in analysis.envs.items():
        stem = file_stem(env_id)
        env_runs = {k: v for k, v in loaded.runs.items() if k.env_id == env_id}
        figures[env_id] = (plot_curves(env, env_runs, out_dir / f"{stem}_curves.png", analysis.ci_level),
                           plot_grid(env, out_dir / f"{stem}_verdicts.png"))
        arm_figures[env_id] = plot_arms(env, env_runs, loaded.arms, out_dir / f"{stem}_arms.png", analysis.ci_level)
        (out_dir / criteria_name(env_id)).write_text(criteria_text(source.name, env))
    dose_figures = {env_id: plot_dose(env, doses[env_id], out_dir / f"{file_stem(env_id)}_dose.png")
                    for env_id, env in analysis.envs.items()}
    report_path = out_dir / "report.md"
    mechanisms = env_mechanisms(analysis, loaded)
    budget_stop = stage.tags.get(names.TAG_BUDGET) if stage is not None else None
    waves = wave_lines(stage.tags) if stage is not None else []
    report_path.write_text(render_markdown(source.name, analysis, figures, out_dir, loaded, mechanisms,
                                           doses, dose_figures, budget_stop, arm_figures, waves))
    summary = analysis_summary(analysis, source.name)
    if budget_stop:
        summary["budget_stop"] = budget_stop
    for env_id, mech in mechanisms.items():
        summary["envs"][env_id]["mechanism"] = mech.to_dict()
    for env_id, env in analysis.envs.items():
        summary["envs"][env_id]["p_star_settleable"] = env.p_star_settleable
        summary["envs"][env_id]["not_settleable"] = {
            f"{m} {c}": design.n for (m, c), (ok, design) in sorted(env.settle.items()) if not ok}
        summary["envs"][env_id]["dose"] = dose_env_dict(doses[env_id], env.settle)
        summary["envs"][env_id]["return_range_source"] = env.facts.range_source or None
        summary["envs"][env_id]["no_p_star"] = not_learned(env) or None
        if env_id not in PAPER_ENVS:
            summary["envs"][env_id]["paper_p_star"] = None  # the paper did not run it
    summary["left_out_runs"] = list(loaded.left_out)
    summary_path = out_dir / "summary.json"
    summary_path.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    return analysis, report_path, summary_path, (*(p for pair in figures.values() for p in pair),
                                                 *dose_figures.values(),
                                                 *(p for p in arm_figures.values() if p is not None))


def criteria_paths(analysis: ThresholdAnalysis, out_dir: Path) -> tuple[Path, ...]:
    """The per-environment criteria files :func:`write_files` wrote into ``out_dir``."""
    return tuple(Path(out_dir) / criteria_name(env_id) for env_id in analysis.envs)


def write_report(
    experiment_name: str, tracking_uri: str, out_dir: Path, margins: Margins | None = None, alpha: float = DEFAULT_ALPHA,
    looks: int = 1, facts: Mapping[str, EnvFacts] | None = None, kl_estimate: str = DEFAULT_KL_ESTIMATE,
    max_seeds: int | None = None,
) -> ReportResult:
    """Analyse the experiment's threshold-stage runs, write the files (:func:`write_files`), log them to a
    new analysis run.

    ``facts``: EnvFacts per env_id to use instead of analysis.margins.env_facts (which uses its table or
    measures the random policy now). Raises ReportError (unknown experiment, no threshold runs) or
    ThresholdError (e.g. no p = 1 runs). Loader notes are issued as ThresholdWarnings too.
    """
    client = MlflowClient(tracking_uri=tracking_uri)
    experiment = find_experiment(client, experiment_name)
    source = MlflowRunSource(client, experiment)
    stage = analysed_stage(source)
    analysis, report_path, summary_path, figure_paths = write_files(
        source, out_dir, margins, alpha, looks, facts, kl_estimate, max_seeds)
    stage_id = stage.run_id if stage is not None else None
    previous = [r.info.run_id for r in analysis_runs(client, experiment, stage_id)]
    tags = {names.TAG_ROLE: names.ROLE_ANALYSIS, names.TAG_STAGE: names.STAGE_THRESHOLD,
            names.TAG_NOTE: "\n".join([f"Threshold analysis of {experiment.name!r}", "", *summary_table(analysis)])}
    if stage_id is not None:
        tags[names.TAG_PARENT] = stage_id
    single = len(analysis.envs) == 1
    p_stars = {names.TAG_P_STAR if single else f"{names.TAG_P_STAR}_{file_stem(env_id)}": env.p_star
               for env_id, env in analysis.envs.items()}
    tags.update({k: f"{v:g}" for k, v in p_stars.items()})
    run_id = store.log_analysis_run(client, experiment.experiment_id, names.ANALYSIS_RUN_NAME, tags, p_stars,
                                       {"alpha": analysis.alpha, "looks": analysis.looks},
                                       (report_path, summary_path, *figure_paths,
                                        *criteria_paths(analysis, out_dir)))
    # The run's report.md (and criteria files) link their files as the MLflow UI can open them
    # (mlflow_links); the copies in out_dir keep the relative links a Markdown viewer follows. The run id
    # exists only now.
    with tempfile.TemporaryDirectory() as tmp:
        for path in (report_path, *criteria_paths(analysis, out_dir)):
            ui_copy = Path(tmp) / path.name
            ui_copy.write_text(mlflow_links(path.read_text(), experiment.experiment_id, run_id))
            client.log_artifact(run_id, str(ui_copy))
    # Only now that the new run is complete: the earlier analysis runs of the stage go (soft delete:
    # MLflow keeps them in its trash until `mlflow gc`), so exactly one live analysis run remains.
    store.delete_runs(client, previous)
    return ReportResult(experiment.name, {e: a.p_star for e, a in analysis.envs.items()}, report_path,
                        figure_paths, run_id, analysis, summary_path, tuple(previous))


def _print_summary(analysis: ThresholdAnalysis, report_path: Path, summary_path: Path, last: str) -> None:
    rows = [SUMMARY_HEADER] + summary_rows(analysis)
    widths = [max(len(r[i]) for r in rows) for i in range(len(SUMMARY_HEADER))]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
    print(f"report: {report_path}")
    print(f"summary: {summary_path}")
    print(last)


def _show(caught: Sequence[warnings.WarningMessage]) -> None:
    for w in caught:
        if issubclass(w.category, ThresholdWarning):
            print(f"warning: {w.message}", file=sys.stderr)
        else:  # not ours (MLflow, matplotlib): show as Python would have
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)


def _archive_main(archive: Path, experiment: str | None, out: Path | None) -> int:
    """``--archive``: the analysis of an archive's tables, written to ``out``; nothing is logged anywhere."""
    from records.archive import ArchiveError, ArchiveRunSource

    try:
        source = ArchiveRunSource(archive)
        if experiment not in (None, source.name):
            raise ReportError(f"{archive} holds experiment '{source.name}', not '{experiment}'")
        settings = source_settings(source)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            analysis, report_path, summary_path, _ = write_files(
                source, out or default_out_dir(source.name), settings.margins, settings.alpha, settings.looks,
                kl_estimate=settings.kl_estimate, max_seeds=settings.max_seeds)
    except (ArchiveError, ReportError, ThresholdError, MarginError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    _show(caught)
    _print_summary(analysis, report_path, summary_path,
                   f"from the archive {archive} (experiment {source.name!r}); no analysis run logged")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Command line; exit code 0 on success, 2 on bad input (message on stderr, no traceback)."""
    parser = argparse.ArgumentParser(prog="python -m study.report", description=__doc__.split("\n\n")[0])
    parser.add_argument("--experiment", help="MLflow experiment (default: the only one with threshold runs)")
    parser.add_argument("--tracking-uri", default=None,
                        help=f"MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else {names.DEFAULT_TRACKING_URI})")
    parser.add_argument("--out", type=Path, help="output folder (default reports/<experiment>)")
    parser.add_argument("--archive", type=Path, help="report from a study archive (python -m records.archive) "
                                                     "instead, read directly; no analysis run is logged")
    args = parser.parse_args(argv)
    if args.archive is not None:
        return _archive_main(args.archive, args.experiment, args.out)
    args.tracking_uri = store.resolve_tracking_uri(args.tracking_uri)
    try:
        experiment = args.experiment
        if experiment is None:
            experiment = find_experiment(MlflowClient(tracking_uri=args.tracking_uri), None).name
        out = args.out or default_out_dir(experiment)
        settings = recorded_settings(MlflowClient(tracking_uri=args.tracking_uri), experiment)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = write_report(experiment, args.tracking_uri, out, settings.margins, settings.alpha,
                                  settings.looks, kl_estimate=settings.kl_estimate, max_seeds=settings.max_seeds)
    except (ReportError, ThresholdError, MarginError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except MlflowException as err:  # an unreachable server or a URI MLflow does not know
        print(f"error: MLflow at {args.tracking_uri}: {err.message}", file=sys.stderr)
        return 2
    _show(caught)
    _print_summary(result.analysis, result.report_path, result.summary_path,
                   f"analysis run: {result.analysis_run_id} (experiment {result.experiment!r})"
                   + (f", replaces {', '.join(result.replaced_runs)}" if result.replaced_runs else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())