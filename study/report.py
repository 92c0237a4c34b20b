"""Threshold report: read a study's threshold-stage runs from MLflow, find p* per environment, write it down.

    python -m study.report [--experiment NAME] [--tracking-uri URI] [--out DIR]

Reads the trial runs tagged role=trial, stage=threshold (study.names), one per (env_id,
subsample_fraction, seed); runs of method vanilla/subsample form the compared arm, steps_matched runs a
second arm shown beside it. Runs whose ``trial_status`` is completed or diverged enter the analysis
(study.threshold.analyse); stopped and failed runs are left out and listed. Writes into DIR (default
``reports/<experiment>``) ``report.md``, ``summary.json`` and per environment a curves PNG and a
verdict-grid PNG, and logs them to an analysis MLflow run (tag role=analysis, stage=threshold) nested
under the latest threshold stage run, with p* as metric and tag and the summary table as its
description. A rerun deletes that stage run's previous analysis run(s) once the new one is complete
(those of other stage runs stay). The study runner calls ``write_report`` at the end of a threshold
stage; by hand, the margins, alpha and looks are those the stage run recorded (``AnalysisSettings``). docs/analysis.md has the method.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display (CI, Ray workers, ssh)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from mlflow.entities import Experiment, Run  # noqa: E402
from mlflow.exceptions import MlflowException  # noqa: E402
from mlflow.tracking import MlflowClient  # noqa: E402
from scipy import stats  # noqa: E402

from study import names, tracking  # noqa: E402
from study.margins import EnvFacts, MarginError, Margins, env_facts  # noqa: E402
from study.threshold import (  # noqa: E402
    BASELINE_P, DEFAULT_ALPHA, MIN_SEEDS, PAPER_P_STAR, EnvResult, History, RunKey,
    SeedRun, ThresholdAnalysis, ThresholdError, ThresholdWarning, Verdict, analyse, final_return, open_p,
    union_grid, window_values,
)
from trainables.ppo.metrics import (  # noqa: E402
    ENTROPY_SQUASHED, EVAL_RETURN, GRAD_NOISE_SCALE, KL_AFTER, RETURN_MEAN, STABILITY_METRICS,
)

THRESHOLD_METHODS = ("vanilla", "subsample")
"""Methods of the compared arm (p = 1 is vanilla). skip_k runs also carry subsample_fraction = 1 and must
not be mistaken for the baseline."""
ARM_METHOD = "steps_matched"
"""The control arm: every transition, as many optimizer steps as subsample at the same p."""
MECHANISM_METRICS: tuple[str, ...] = (KL_AFTER, ENTROPY_SQUASHED, GRAD_NOISE_SCALE)
"""Mechanism inputs shown when present (not judged)."""
READ_METRICS: tuple[str, ...] = (*STABILITY_METRICS, RETURN_MEAN, *MECHANISM_METRICS)
"""Every metric the report reads from a trial run."""

USED_STATUSES: tuple[str, ...] = (names.STATUS_COMPLETED, names.STATUS_DIVERGED)
"""``trial_status`` values that enter the analysis (``diverged``: an outcome, see study.threshold.SeedRun)."""
LEFT_OUT_STATUSES: tuple[str, ...] = (names.STATUS_STOPPED, names.STATUS_FAILED)
"""``trial_status`` values the loader leaves out and lists."""
PARAM_ROLLOUT = "rollout_steps"
"""Config name of T, the rollout length (B_simple / T beside p*)."""


class ReportError(ValueError):
    """Bad input to the report (unknown experiment, no threshold runs); the message says what to fix."""


@dataclass(frozen=True)
class LoadedRuns:
    """What the loader found in the experiment."""

    runs: dict[RunKey, SeedRun]
    """The compared arm (vanilla/subsample) with status completed or diverged."""
    arm: dict[RunKey, SeedRun]
    """steps_matched runs with status completed or diverged (empty if none)."""
    left_out: list[str]
    """One line per run left out because of its status (stopped, failed, unknown)."""
    notes: list[str]
    """Everything else skipped or assumed."""
    rollout_steps: dict[str, float] = field(default_factory=dict)
    """env_id -> rollout_steps param of its p = 1 runs (when recorded)."""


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


# -- reading MLflow ------------------------------------------------------------------------------------

def find_experiment(client: MlflowClient, name: str | None) -> Experiment:
    """The named experiment, or the only one holding threshold runs when no name is given."""
    if name is not None:
        experiment = client.get_experiment_by_name(name)
        if experiment is None:
            listed = ", ".join(sorted(e.name for e in client.search_experiments())) or "none"
            raise ReportError(f"unknown experiment {name!r} at {client.tracking_uri}; experiments: {listed}")
        return experiment
    experiments, with_runs = tracking.experiments_with(client, tracking.trial_filter(names.STAGE_THRESHOLD))
    if len(with_runs) == 1:
        return with_runs[0]
    if not with_runs:
        listed = ", ".join(sorted(e.name for e in experiments)) or "none"
        raise ReportError(f"no experiment at {client.tracking_uri} has threshold-stage runs (experiments: "
                          f"{listed}); run a threshold stage first, or pass --tracking-uri")
    listed = ", ".join(sorted(e.name for e in with_runs))
    raise ReportError(f"several experiments have threshold-stage runs ({listed}); pick one with --experiment")


def _histories(client: MlflowClient, run: Run) -> dict[str, History]:
    out: dict[str, History] = {}
    for metric in READ_METRICS:
        if metric not in run.data.metrics:  # never logged: skip the round trip
            continue
        steps, values = tracking.metric_history(client, run.info.run_id, metric)
        if steps.size:
            out[metric] = History(steps, values)
    return out


def load_threshold_runs(client: MlflowClient, experiment: Experiment, stage_run_id: str | None = None) -> LoadedRuns:
    """Every usable threshold-stage trial run of the experiment, by arm, with what was left out and why.

    ``stage_run_id``: only the runs nested under that threshold stage run; None: those of
    :func:`analysed_stage_run` (so that a stage run afresh is not mixed with an earlier one), else every
    threshold trial run (stores written before stage runs). A missing
    ``trial_status`` tag counts as completed (stores written before the tag). If one (env, p, seed) of an
    arm appears twice, the later run is kept.
    """
    notes: list[str] = []
    left_out: list[str] = []
    if stage_run_id is None:
        stage = analysed_stage_run(client, experiment)
        stage_run_id = stage.info.run_id if stage is not None else None
    found = tracking.search_all(client, experiment.experiment_id,
                                tracking.trial_filter(names.STAGE_THRESHOLD, stage_run_id))
    if not found:
        raise ReportError(f"experiment {experiment.name!r} has no threshold-stage runs "
                          f"(tags {names.TAG_ROLE}={names.ROLE_TRIAL}, "
                          f"{names.TAG_STAGE}={names.STAGE_THRESHOLD})")
    chosen: dict[tuple[str, RunKey], Run] = {}
    for run in sorted(found, key=lambda r: r.info.start_time or 0):
        tags, run_id = run.data.tags, run.info.run_id
        missing = [t for t in (names.TAG_ENV, names.TAG_P, names.TAG_SEED) if t not in tags]
        if missing:
            notes.append(f"run {run_id}: skipped, tag(s) {', '.join(missing)} missing")
            continue
        method = tags.get(names.TAG_METHOD, "subsample")
        if method in THRESHOLD_METHODS:
            arm = "subsample"
        elif method == ARM_METHOD:
            arm = ARM_METHOD
        else:
            notes.append(f"run {run_id}: skipped, method {method!r} is not one of "
                         f"{', '.join((*THRESHOLD_METHODS, ARM_METHOD))}")
            continue
        try:
            key = RunKey(tags[names.TAG_ENV], float(tags[names.TAG_P]), int(float(tags[names.TAG_SEED])))
        except ValueError:
            notes.append(f"run {run_id}: skipped, tags {names.TAG_P}={tags[names.TAG_P]!r} / "
                         f"{names.TAG_SEED}={tags[names.TAG_SEED]!r} are not numbers")
            continue
        status = tags.get(names.TAG_TRIAL_STATUS, names.STATUS_COMPLETED)
        where = f"env {key.env_id!r} {method} p={key.p:g} seed={key.seed} (run {run_id})"
        if status not in USED_STATUSES:
            why = "" if status in LEFT_OUT_STATUSES else f" (not one of {', '.join(USED_STATUSES)})"
            left_out.append(f"{where}: trial_status {status!r}{why}")
            continue
        if (arm, key) in chosen:
            notes.append(f"env {key.env_id!r} {arm} p={key.p:g} seed={key.seed}: two runs "
                         f"({chosen[(arm, key)].info.run_id}, {run_id}); using the later one")
        chosen[(arm, key)] = run
    if not any(arm == "subsample" for arm, _ in chosen):
        raise ReportError(f"experiment {experiment.name!r}: no usable threshold-stage runs of method "
                          f"{' or '.join(THRESHOLD_METHODS)} ({len(left_out)} left out by status, "
                          f"{len(notes)} skipped: " + "; ".join([*left_out, *notes][:3]) + ")")
    runs: dict[RunKey, SeedRun] = {}
    arm_runs: dict[RunKey, SeedRun] = {}
    rollout: dict[str, float] = {}
    for (arm, key), run in chosen.items():
        seed_run = SeedRun(_histories(client, run), run.data.tags.get(names.TAG_TRIAL_STATUS, names.STATUS_COMPLETED))
        (runs if arm == "subsample" else arm_runs)[key] = seed_run
        if arm == "subsample" and key.p == BASELINE_P and PARAM_ROLLOUT in run.data.params:
            try:
                rollout[key.env_id] = float(run.data.params[PARAM_ROLLOUT])
            except ValueError:
                pass
    return LoadedRuns(runs, arm_runs, left_out, notes, rollout)


def analysed_stage_run(client: MlflowClient, experiment: Experiment) -> Run | None:
    """The latest threshold stage run that holds threshold trial runs (None: no stage run has any)."""
    stages = tracking.search_all(client, experiment.experiment_id, f"tags.{names.TAG_ROLE} = '{names.ROLE_STAGE}' "
                                 f"and tags.{names.TAG_STAGE} = '{names.STAGE_THRESHOLD}'")
    for stage in sorted(stages, key=lambda r: r.info.start_time or 0, reverse=True):
        if tracking.search_all(client, experiment.experiment_id,
                               tracking.trial_filter(names.STAGE_THRESHOLD, stage.info.run_id), max_results=1):
            return stage
    return None


def analysis_runs(client: MlflowClient, experiment: Experiment, stage_run_id: str | None) -> list[Run]:
    """The live analysis runs of one threshold stage run (what a new report of it replaces); None: the
    analysis runs nested under no stage run (stores written before stage runs). Those of other stage
    runs are kept."""
    found = tracking.search_all(client, experiment.experiment_id, f"tags.{names.TAG_ROLE} = '{names.ROLE_ANALYSIS}' "
                                f"and tags.{names.TAG_STAGE} = '{names.STAGE_THRESHOLD}'")
    return [r for r in found if r.data.tags.get(names.TAG_PARENT) == stage_run_id]


@dataclass(frozen=True)
class AnalysisSettings:
    """What a threshold analysis uses beyond the runs; the threshold stage run records it as params
    (``names.PARAM_MARGINS``, ``PARAM_ALPHA``, ``PARAM_LOOKS``) so that a report written by hand later
    analyses the stage as the study did."""

    margins: Margins
    """The declared margins (defaults with the study file's overrides)."""
    alpha: float = DEFAULT_ALPHA
    """Overall error rate of an equivalence claim."""
    looks: int = 1
    """Planned looks (seed waves) alpha is split over."""

    def to_params(self) -> dict[str, str]:
        """The stage run's params."""
        return {names.PARAM_MARGINS: json.dumps(self.margins.to_dict(), sort_keys=True),
                names.PARAM_ALPHA: repr(float(self.alpha)), names.PARAM_LOOKS: str(int(self.looks))}

    @classmethod
    def from_params(cls, params: Mapping[str, str]) -> AnalysisSettings | None:
        """The settings a stage run recorded; None when it recorded none (a store written before they
        were recorded). Raises ReportError for a recorded value that cannot be read."""
        if not any(k in params for k in (names.PARAM_MARGINS, names.PARAM_ALPHA, names.PARAM_LOOKS)):
            return None
        try:
            margins = Margins.from_dict(json.loads(params.get(names.PARAM_MARGINS, "{}")), names.PARAM_MARGINS)
            return cls(margins, float(params.get(names.PARAM_ALPHA, DEFAULT_ALPHA)),
                       int(params.get(names.PARAM_LOOKS, 1)))
        except (ValueError, TypeError) as exc:  # MarginError is a ValueError, as is a JSON error
            raise ReportError(f"the threshold stage run's analysis params cannot be read: {exc}") from None


# -- small statistics for the report -------------------------------------------------------------------

def mean_ci(values: Sequence[float], level: float) -> tuple[float, float, float]:
    """(mean, low, high): one-sample t interval at ``level`` over seeds; NaN bounds below 2 values."""
    x = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(np.mean(x))
    if x.size < 2:
        return mean, math.nan, math.nan
    half = float(stats.t.ppf(0.5 + level / 2, x.size - 1)) * float(np.std(x, ddof=1)) / math.sqrt(x.size)
    return mean, mean - half, mean + half


def mean_band(histories: Sequence[History], level: float = 0.9) -> tuple[np.ndarray, ...]:
    """Mean across seeds and a t-interval band at each env_step of the union grid.

    The seeds on their union grid (study.threshold.union_grid: each linearly interpolated within its own
    range only, non-finite values dropped). Band: mean +- t_{(1+level)/2, n-1} sd / sqrt(n) over the n
    seeds present (n >= 2). Returns (steps, mean, low, high), each shape (G,).
    """
    grid, y = union_grid(histories)
    n = np.sum(np.isfinite(y), axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns and n = 1 give NaN, as they should
        mean = np.nanmean(y, axis=0)
        half = stats.t.ppf((1 + level) / 2, np.maximum(n - 1, 1)) * np.nanstd(y, axis=0, ddof=1) / np.sqrt(n)
    half[n < 2] = np.nan
    return grid, mean, mean - half, mean + half


# -- figures -------------------------------------------------------------------------------------------

def default_out_dir(experiment: str) -> Path:
    """Where a report goes unless told otherwise: ``reports/<experiment>``."""
    return Path("reports") / _file_stem(experiment)


def _file_stem(text: str) -> str:
    """A file-name-safe version of an env id or experiment name ("ALE/Pong-v5" -> "ALE_Pong-v5")."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "unnamed"


def _p_colors(p_values: Sequence[float]) -> dict[float, tuple[float, ...] | str]:
    """Baseline black; lower p from green to purple (viridis, its pale yellow end left out)."""
    below = sorted((p for p in p_values if p < BASELINE_P), reverse=True)
    cmap = plt.get_cmap("viridis")
    colors: dict[float, tuple[float, ...] | str] = {BASELINE_P: "black"}
    for i, p in enumerate(below):
        colors[p] = cmap(0.85 * (1.0 - i / max(len(below) - 1, 1)))
    return colors


def curve_metrics(runs: Mapping[RunKey, SeedRun]) -> tuple[str, ...]:
    """The metrics the curves plot shows: the six stability metrics, then each mechanism input present."""
    present = {m for run in runs.values() for m in run.histories}
    return (*STABILITY_METRICS, *(m for m in (RETURN_MEAN, *MECHANISM_METRICS) if m in present))


def _grid_shape(n: int, columns: int = 3) -> tuple[int, int]:
    """(rows, columns) holding n panels: every metric gets a panel, none is dropped."""
    cols = min(columns, max(n, 1))
    return math.ceil(n / cols), cols


def plot_curves(env: EnvResult, runs: Mapping[RunKey, SeedRun], path: Path, level: float) -> Path:
    """One panel per shown metric vs env_steps, one line per p (seed mean with a t band at ``level``);
    the learning window shaded blue, the tail window grey."""
    metrics = curve_metrics(runs)
    p_values = sorted({k.p for k in runs}, reverse=True)
    colors = _p_colors(p_values)
    rows, cols = _grid_shape(len(metrics))
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.6 * rows), sharex=True, squeeze=False)
    for ax, metric in zip(axes.flat, metrics):
        learning, tail = env.windows.get("learning"), env.windows.get("tail")
        if learning is not None:
            ax.axvspan(learning.start, learning.end, color="tab:blue", alpha=0.07, lw=0)
        if tail is not None:
            ax.axvspan(tail.start, tail.end, color="grey", alpha=0.10, lw=0)
        for p in p_values:
            group = [run.histories[metric] for k, run in runs.items()
                     if k.p == p and metric in run.histories and len(run.histories[metric].steps)]
            if not group:
                continue
            steps, mean, low, high = mean_band(group, level)
            ax.plot(steps, mean, color=colors[p], lw=1.2, label=f"p = {p:g} (n={len(group)})")
            ax.fill_between(steps, low, high, color=colors[p], alpha=0.15, lw=0)
        if metric == EVAL_RETURN:
            ax.axhline(env.facts.random_return, color="tab:red", lw=0.8, ls=":", label="random policy")
        ax.set_title(metric + ("" if metric in STABILITY_METRICS else " (not judged)"))
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(metrics):]:
        ax.set_visible(False)
    for i, ax in enumerate(axes.flat[:len(metrics)]):
        if i + cols >= len(metrics):  # nothing shown below it: it carries the env_steps axis
            ax.tick_params(labelbottom=True)
            ax.set_xlabel("env_steps")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(f"{env.env_id}: seed mean with {level:.0%} t band; shaded: learning window (blue), "
                 "tail window (grey)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


VERDICT_COLORS: dict[Verdict, str] = {
    Verdict.EQUIVALENT: "#4caf50", Verdict.DIFFERENT: "#e53935",
    Verdict.INCONCLUSIVE: "#ffb300", Verdict.INSUFFICIENT: "#9e9e9e",
}
"""The grid's four verdict colours."""
_VERDICT_CODE = {v: i for i, v in enumerate(VERDICT_COLORS)}


def grid_metrics(env: EnvResult) -> tuple[str, ...]:
    """The metrics the verdict grid shows: every metric that has a verdict, in the analysis' order."""
    seen: dict[str, None] = {}
    for _, metric in env.verdicts:
        seen.setdefault(metric, None)
    return tuple(seen)


def plot_grid(env: EnvResult, path: Path) -> Path:
    """p-by-metric grid in the four verdict colours; text: deciding criterion and estimate / margin."""
    metrics = grid_metrics(env)
    codes = np.array([[_VERDICT_CODE[env.verdicts[(p, m)].verdict] for m in metrics] for p in env.p_values],
                     dtype=float).reshape(len(env.p_values), len(metrics))
    fig, ax = plt.subplots(figsize=(1.9 * len(metrics) + 2.5, 0.75 * max(len(env.p_values), 1) + 2.2))
    ax.imshow(codes, cmap=ListedColormap(list(VERDICT_COLORS.values())), vmin=-0.5,
              vmax=len(VERDICT_COLORS) - 0.5, aspect="auto")
    for i, p in enumerate(env.p_values):
        for j, metric in enumerate(metrics):
            v = env.verdicts[(p, metric)]
            ratio = v.estimate / v.margin if math.isfinite(v.estimate) and math.isfinite(v.margin) else math.nan
            text = f"{v.deciding.name}\n" + ("n/a" if not math.isfinite(ratio) else f"{ratio:+.2f} M")
            ax.text(j, i, text, ha="center", va="center", fontsize=7, color="black")
    labels = []
    for p in env.p_values:
        marks = (["p*"] if p == env.p_star else []) + (["stop"] if p == env.stop_p else []) \
            + (["paper"] if math.isclose(p, PAPER_P_STAR) else [])
        labels.append(f"p = {p:g}" + (f" ({', '.join(marks)})" if marks else ""))
    ax.set_yticks(range(len(env.p_values)), labels)
    ax.set_xticks(range(len(metrics)), metrics, rotation=20)
    ax.legend(handles=[Patch(color=c, label=v.value) for v, c in VERDICT_COLORS.items()],
              loc="upper center", bbox_to_anchor=(0.5, -0.3), ncol=4, fontsize=8, frameon=False)
    ax.set_title(f"{env.env_id}: verdict against p = 1 (text: deciding criterion, estimate in margins M)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# -- Markdown ------------------------------------------------------------------------------------------

def _fmt(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.4g}"


def _interval(env: EnvResult) -> str:
    low = "none" if env.p_different is None else f"{env.p_different:g}"
    return f"[{low}, {env.p_star:g}]"


def summary_rows(analysis: ThresholdAnalysis) -> list[tuple[str, str, str, str, str]]:
    """(env, p*, interval [p_different, p*], stop reason, paper's p*) per environment."""
    return [(env.env_id, f"{env.p_star:g}", _interval(env), env.stop_reason, f"{env.paper_p_star:g}")
            for env in analysis.envs.values()]


SUMMARY_HEADER = ("env", "p*", "[p_different, p*]", "stop reason", "paper's p*")


def summary_table(analysis: ThresholdAnalysis) -> list[str]:
    """The summary table as Markdown lines (report.md and the analysis run's description)."""
    return ([f"| {' | '.join(SUMMARY_HEADER)} |", "|" + "---|" * len(SUMMARY_HEADER)]
            + [f"| {' | '.join(row)} |" for row in summary_rows(analysis)])


def method_lines(analysis: ThresholdAnalysis) -> list[str]:
    """The method section, generated from the margins, alpha and windows actually used."""
    m, w = analysis.margins, analysis.windows
    fallback = ("none declared: value_bias is insufficient where return_mean is missing"
                if m.value_bias_fallback is None else f"{m.value_bias_fallback:g} (absolute)")
    looks = (f"{analysis.looks} planned looks (seed waves): Bonferroni split, alpha / looks = "
             f"{analysis.alpha:g} / {analysis.looks} = {analysis.alpha_per_look:.4g} per look"
             if analysis.looks > 1 else "1 look (a fixed seed list): alpha is not split")
    return [
        "## Method", "",
        f"- Per seed: final return = mean of the evaluations (each point of the `eval_return` history is one "
        f"evaluation) in the last {w.final_fraction:.0%} of training; a diverged seed counts as the random "
        "policy's return. For kl, entropy, explained_variance, value_bias and critic_loss, on two windows: "
        "level = window mean (log of it for kl and critic_loss), variability = log of "
        "std(diff(x)) / sqrt(2). A seed with fewer than "
        f"{w.min_values} values in a window has no value there.",
        f"- Windows: tail = last {w.tail_fraction:.0%} of training; learning = first update to where the "
        f"baseline's seed-mean eval curve first reaches random + {w.learning_level:g} x (baseline final "
        "return - random). Their env_steps are stated per environment below.",
        f"- Each criterion: Welch t interval of (seed mean at p) - (seed mean at p = 1) at level "
        f"{analysis.ci_level:.4g} (two one-sided tests at {analysis.alpha_per_look:.4g}); equivalent if it "
        "lies inside the margin, different if it lies entirely beyond it, inconclusive otherwise, "
        f"insufficient with fewer than {MIN_SEEDS} seeds on a side. Return and variability are one-sided "
        "(a higher return and a steadier metric never count against p).",
        f"- Error rate: alpha = {analysis.alpha:g}; {looks}.",
        "- A metric takes the most serious verdict of its criteria: different > insufficient > "
        "inconclusive > equivalent. p* = the last p of the walk down from p = 1 that is equivalent on all "
        "six metrics (fixed-sequence: 'every p >= p* is equivalent' holds at alpha without further "
        "correction); p_different = the largest p shown different; p* lies in [p_different, p*].",
        f"- Seeds needed (inconclusive criteria): seeds per side for {0.8:.0%} power at the observed SDs if "
        "the observed estimate is the true difference (noncentral t, Welch df, tests at alpha / looks); "
        "n/a where the estimate sits on the margin's edge or more than 100 seeds would be needed.",
        "",
        "| metric | criterion | margin (declared) |", "|---|---|---|",
        f"| eval_return | final_return (a drop hurts) | {m.eval_return:g} x (baseline final return - random "
        "return) |",
        f"| kl | level (log ratio) | factor {m.kl:g} either way: log({m.kl:g}) = {math.log(m.kl):.4g} |",
        f"| critic_loss | level (log ratio) | factor {m.critic_loss:g} either way: log({m.critic_loss:g}) = "
        f"{math.log(m.critic_loss):.4g} |",
        f"| entropy | level (difference) | {m.entropy:g} nats x action dimensions |",
        f"| explained_variance | level (difference) | {m.explained_variance:g} |",
        f"| value_bias | level (difference) | {m.value_bias:g} x baseline's mean abs(return_mean) in the window; "
        f"fallback: {fallback} |",
        f"| all five above | variability (log ratio, an increase hurts) | factor {m.variability:g}: "
        f"log({m.variability:g}) = {math.log(m.variability):.4g} |",
        "",
    ]


def _criteria_table(env: EnvResult) -> list[str]:
    lines = ["| p | metric | criterion | verdict | estimate | CI | margin | seeds (p / 1) | seeds needed "
             "| values per seed (p; 1) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for p in env.p_values:
        for metric in grid_metrics(env):
            v = env.verdicts[(p, metric)]
            for c in v.criteria:
                needed = "" if c.seeds_needed is None else (
                    str(c.seeds_needed.n) if c.seeds_needed.n is not None else f"n/a ({c.seeds_needed.note})")
                mark = " (deciding)" if c is v.deciding and len(v.criteria) > 1 else ""
                lines.append(
                    f"| {p:g} | {metric} | {c.name}{mark} | {c.verdict.value} "
                    f"| {_fmt(c.estimate)} | [{_fmt(c.ci_low)}, {_fmt(c.ci_high)}] | {_fmt(c.margin)} "
                    f"| {c.n_p} / {c.n_baseline} | {needed} "
                    f"| {c.values_p[0]}-{c.values_p[1]}; {c.values_baseline[0]}-{c.values_baseline[1]} |")
    return lines


def _tail_level(run: SeedRun, metric: str, env: EnvResult, median: bool = False) -> float:
    history = run.histories.get(metric)
    tail = env.windows.get("tail")
    if history is None or tail is None:
        return math.nan
    values = window_values(history, tail)
    if not values.size:
        return math.nan
    return float(np.median(values) if median else np.mean(values))


def mechanism_lines(
    env: EnvResult, runs: Mapping[RunKey, SeedRun], arm: Mapping[RunKey, SeedRun], rollout_steps: float | None,
    level: float,
) -> list[str]:
    """Mechanism inputs: tail levels of kl_after / entropy_squashed / median grad_noise_scale per p, the
    steps_matched arm's return beside subsample's, B_simple / T at p = 1. Empty when none is present."""
    lines: list[str] = []
    present = [m for m in MECHANISM_METRICS if any(m in r.histories for r in runs.values())]
    ps = sorted({k.p for k in runs}, reverse=True)
    if present:
        lines += ["### Mechanism inputs (not judged)", "",
                  f"Tail window, seed mean [{level:.0%} t interval]; grad_noise_scale: median over updates per "
                  "seed.", "", "| p | " + " | ".join(present) + " |", "|---|" + "---|" * len(present)]
        for p in ps:
            cells = []
            for metric in present:
                values = [_tail_level(r, metric, env, median=metric == GRAD_NOISE_SCALE)
                          for k, r in runs.items() if k.p == p]
                mean, low, high = mean_ci(values, level)
                cells.append(f"{_fmt(mean)} [{_fmt(low)}, {_fmt(high)}]")
            lines.append(f"| {p:g} | " + " | ".join(cells) + " |")
        lines.append("")
    if GRAD_NOISE_SCALE in present:
        b = mean_ci([_tail_level(r, GRAD_NOISE_SCALE, env, median=True)
                     for k, r in runs.items() if k.p == BASELINE_P], level)
        if rollout_steps:
            lines += [f"B_simple / T at p = 1: {_fmt(b[0] / rollout_steps)} [{_fmt(b[1] / rollout_steps)}, "
                      f"{_fmt(b[2] / rollout_steps)}] (B_simple {_fmt(b[0])}, T = rollout_steps "
                      f"{rollout_steps:g}), beside p* = {env.p_star:g}", ""]
        else:
            lines += [f"B_simple at p = 1: {_fmt(b[0])} (no rollout_steps param on the p = 1 runs, so no "
                      f"B_simple / T), beside p* = {env.p_star:g}", ""]
    if arm:
        final = env.windows["final"]
        assert final is not None
        arm_ps = sorted({k.p for k in arm} | set(ps), reverse=True)
        lines += ["### steps_matched arm", "",
                  f"Final return per seed (as in the analysis), seed mean [{level:.0%} t interval] (seeds).", "",
                  "| p | subsample | steps_matched |", "|---|---|---|"]
        for p in arm_ps:
            cells = []
            for group in (runs, arm):
                values = [final_return(r, final, env.facts.random_return)[0] for k, r in group.items() if k.p == p]
                mean, low, high = mean_ci(values, level)
                cells.append("-" if not values else
                             f"{_fmt(mean)} [{_fmt(low)}, {_fmt(high)}] ({len(values)})")
            lines.append(f"| {p:g} | {cells[0]} | {cells[1]} |")
        lines.append("")
    return lines


def render_markdown(
    experiment: str, analysis: ThresholdAnalysis, figures: Mapping[str, tuple[Path, Path]], out_dir: Path,
    loaded: LoadedRuns,
) -> str:
    """report.md text; figures: env_id -> (curves PNG, grid PNG), embedded relative to out_dir."""
    lines = [f"# Threshold report: {experiment}", "",
             "p* is the lowest subsampling fraction p such that it and every larger tested p are shown "
             "equivalent to p = 1 on all six stability metrics; the true threshold lies in "
             "[p_different, p*]. 'inconclusive' and 'insufficient' mean more seeds are needed, never "
             "'agrees'.", ""]
    lines += summary_table(analysis) + [""] + method_lines(analysis)
    for env in analysis.envs.values():
        curves, grid = figures[env.env_id]
        env_runs = {k: r for k, r in loaded.runs.items() if k.env_id == env.env_id}
        env_arm = {k: r for k, r in loaded.arm.items() if k.env_id == env.env_id}
        seeds = ", ".join(f"p={p:g}: {n}" for p, n in sorted(env.n_seeds.items(), reverse=True))
        spans = []
        for name in ("final", "tail", "learning"):
            span = env.windows.get(name)
            spans.append(f"{name} [{span.start:g}, {span.end:g}]" if span is not None else f"{name}: none")
        source = ("from the table in study/margins.py" if env.facts.source == "table"
                  else "measured at report time (100 seeded episodes of uniform random actions)")
        opened = open_p(env)
        lines += [f"## {env.env_id}", "",
                  f"- p* = {env.p_star:g}, interval {_interval(env)} (paper: {env.paper_p_star:g}); "
                  f"{env.stop_reason}",
                  f"- seeds per p: {seeds}; budget {env.budget:g} env_steps",
                  f"- windows (env_steps): {'; '.join(spans)}; learning target return "
                  f"{_fmt(env.learning_target)}",
                  f"- random-policy return {env.facts.random_return:g} ({source}); action dimensions "
                  f"{env.facts.action_dims}",
                  "- non-monotone: " + (", ".join(f"p = {p:g}" for p in env.non_monotone) +
                                        " look equivalent below the stop" if env.non_monotone else "none"),
                  "- open p (more seeds can change p*): " + (", ".join(f"{p:g}" for p in opened) or "none"),
                  "- diverged seeds: " + (", ".join(f"p={d.p:g} seed {d.seed} (at {d.last_env_steps:g})"
                                                    for d in env.diverged) or "none"),
                  "", f"![curves]({curves.relative_to(out_dir).as_posix()})", "",
                  f"![verdicts]({grid.relative_to(out_dir).as_posix()})", ""]
        lines += mechanism_lines(env, env_runs, env_arm, loaded.rollout_steps.get(env.env_id), analysis.ci_level)
        lines += ["### Criteria", ""] + _criteria_table(env) + [""]
    if loaded.left_out:
        lines += ["## Runs left out by status", ""] + [f"- {w}" for w in loaded.left_out] + [""]
    if loaded.notes or analysis.warnings:
        lines += ["## Notes", ""] + [f"- {w}" for w in (*loaded.notes, *analysis.warnings)] + [""]
    return "\n".join(lines)


# -- the report ----------------------------------------------------------------------------------------

def write_report(
    experiment_name: str, tracking_uri: str, out_dir: Path, margins: Margins | None = None, alpha: float = DEFAULT_ALPHA,
    looks: int = 1, facts: Mapping[str, EnvFacts] | None = None,
) -> ReportResult:
    """Analyse the experiment's threshold-stage runs, write the files, log them to a new analysis run.

    ``facts``: EnvFacts per env_id to use instead of study.margins.env_facts (which uses its table or
    measures the random policy now). Raises ReportError (unknown experiment, no threshold runs) or
    ThresholdError (e.g. no p = 1 runs). Loader notes are issued as ThresholdWarnings too.
    """
    client = MlflowClient(tracking_uri=tracking_uri)
    experiment = find_experiment(client, experiment_name)
    stage = analysed_stage_run(client, experiment)
    loaded = load_threshold_runs(client, experiment, stage.info.run_id if stage is not None else None)
    for text in (*loaded.left_out, *loaded.notes):
        warnings.warn(text, ThresholdWarning, stacklevel=2)
    env_ids = sorted({k.env_id for k in loaded.runs})
    given = dict(facts or {})
    used_facts = {e: given[e] if e in given else env_facts(e) for e in env_ids}
    analysis = analyse(loaded.runs, used_facts, margins, alpha, looks)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures: dict[str, tuple[Path, Path]] = {}
    for env_id, env in analysis.envs.items():
        stem = _file_stem(env_id)
        env_runs = {k: v for k, v in loaded.runs.items() if k.env_id == env_id}
        figures[env_id] = (plot_curves(env, env_runs, out_dir / f"{stem}_curves.png", analysis.ci_level),
                           plot_grid(env, out_dir / f"{stem}_verdicts.png"))
    report_path = out_dir / "report.md"
    report_path.write_text(render_markdown(experiment.name, analysis, figures, out_dir, loaded))
    summary = analysis.to_summary(experiment.name)
    summary["left_out_runs"] = list(loaded.left_out)
    summary_path = out_dir / "summary.json"
    summary_path.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    figure_paths = tuple(p for pair in figures.values() for p in pair)

    previous = [r.info.run_id for r in analysis_runs(client, experiment, stage.info.run_id if stage else None)]
    tags = {names.TAG_ROLE: names.ROLE_ANALYSIS, names.TAG_STAGE: names.STAGE_THRESHOLD,
            names.TAG_NOTE: "\n".join([f"Threshold analysis of {experiment.name!r}", "", *summary_table(analysis)])}
    if stage is not None:
        tags[names.TAG_PARENT] = stage.info.run_id
    single = len(analysis.envs) == 1
    p_stars = {names.TAG_P_STAR if single else f"{names.TAG_P_STAR}_{_file_stem(env_id)}": env.p_star
               for env_id, env in analysis.envs.items()}
    tags.update({k: f"{v:g}" for k, v in p_stars.items()})
    run_id = tracking.log_analysis_run(client, experiment.experiment_id, names.ANALYSIS_RUN_NAME, tags, p_stars,
                                       {"alpha": analysis.alpha, "looks": analysis.looks},
                                       (report_path, summary_path, *figure_paths))
    # Only now that the new run is complete: the earlier analysis runs of the stage go (soft delete:
    # MLflow keeps them in its trash until `mlflow gc`), so exactly one live analysis run remains.
    tracking.delete_runs(client, previous)
    return ReportResult(experiment.name, {e: a.p_star for e, a in analysis.envs.items()}, report_path,
                        figure_paths, run_id, analysis, summary_path, tuple(previous))


def _print_summary(result: ReportResult) -> None:
    rows = [SUMMARY_HEADER] + summary_rows(result.analysis)
    widths = [max(len(r[i]) for r in rows) for i in range(len(SUMMARY_HEADER))]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
    print(f"report: {result.report_path}")
    print(f"summary: {result.summary_path}")
    print(f"analysis run: {result.analysis_run_id} (experiment {result.experiment!r})"
          + (f", replaces {', '.join(result.replaced_runs)}" if result.replaced_runs else ""))


def recorded_settings(client: MlflowClient, experiment_name: str) -> AnalysisSettings:
    """The analysis settings the analysed threshold stage run recorded; else the defaults, with a printed
    note (a store written before the settings were recorded, or runs under no stage run)."""
    experiment = find_experiment(client, experiment_name)
    stage = analysed_stage_run(client, experiment)
    settings = AnalysisSettings.from_params(stage.data.params) if stage is not None else None
    if settings is not None:
        return settings
    where = f"stage run {stage.info.run_id}" if stage is not None else "no threshold stage run"
    print(f"note: {where} records no analysis settings; using the default margins, alpha {DEFAULT_ALPHA:g} "
          "and 1 look (a study's margins overrides and seed waves are not known here)")
    return AnalysisSettings(Margins())


def main(argv: Sequence[str] | None = None) -> int:
    """Command line; exit code 0 on success, 2 on bad input (message on stderr, no traceback)."""
    parser = argparse.ArgumentParser(prog="python -m study.report", description=__doc__.split("\n\n")[0])
    parser.add_argument("--experiment", help="MLflow experiment (default: the only one with threshold runs)")
    parser.add_argument("--tracking-uri", default=None,
                        help=f"MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else {names.DEFAULT_TRACKING_URI})")
    parser.add_argument("--out", type=Path, help="output folder (default reports/<experiment>)")
    parser.add_argument("--archive", type=Path, help="report from a study archive (python -m study.archive) instead")
    args = parser.parse_args(argv)
    if args.archive is not None:  # imported into a temporary store, then this same command on it
        from study.archive import report_main

        return report_main(args.archive, args.experiment, args.out, main)
    args.tracking_uri = tracking.resolve_tracking_uri(args.tracking_uri)
    try:
        experiment = args.experiment
        if experiment is None:
            experiment = find_experiment(MlflowClient(tracking_uri=args.tracking_uri), None).name
        out = args.out or default_out_dir(experiment)
        settings = recorded_settings(MlflowClient(tracking_uri=args.tracking_uri), experiment)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = write_report(experiment, args.tracking_uri, out, settings.margins, settings.alpha,
                                  settings.looks)
    except (ReportError, ThresholdError, MarginError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except MlflowException as err:  # an unreachable server or a URI MLflow does not know
        print(f"error: MLflow at {args.tracking_uri}: {err.message}", file=sys.stderr)
        return 2
    for w in caught:
        if issubclass(w.category, ThresholdWarning):
            print(f"warning: {w.message}", file=sys.stderr)
        else:  # not ours (MLflow, matplotlib): show as Python would have
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    _print_summary(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
