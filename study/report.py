"""Threshold report: read a study's threshold-stage runs from MLflow, find p* per environment, write plots.

    python -m study.report [--experiment NAME] [--tracking-uri URI] [--out DIR]

Reads the trial runs tagged role=trial, stage=threshold (study.names), groups them by env_id /
subsample_fraction / seed tags, runs study.threshold.analyse, and writes into DIR (default
``reports/<experiment>``) per environment a metric-curve PNG and an agreement-grid PNG, plus
``report.md`` embedding them with the summary and per-environment tables. All files are logged as
artifacts of a new MLflow run (tag role=analysis, run name "analysis") in the same experiment.
The study runner calls ``write_report`` at the end of a threshold stage.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display (CI, Ray workers, ssh)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from mlflow.entities import Experiment, Run  # noqa: E402
from mlflow.exceptions import MlflowException  # noqa: E402
from mlflow.tracking import MlflowClient  # noqa: E402
from scipy import stats  # noqa: E402

from study import names  # noqa: E402
from study.threshold import (  # noqa: E402
    BASELINE_P, PAPER_P_STAR, AgreementCriteria, EnvThreshold, History, RunKey, ThresholdAnalysis,
    ThresholdError, ThresholdWarning, Verdict, analyse,
)
from trainables.ppo.metrics import EVAL_RETURN, STABILITY_METRICS  # noqa: E402

THRESHOLD_METHODS = ("vanilla", "subsample")
"""Methods whose p is a subsampling fraction. skip_k runs also carry subsample_fraction = 1 and must
not be mistaken for the p = 1 baseline."""

_FILTER = (f"tags.{names.TAG_ROLE} = '{names.ROLE_TRIAL}' "
           f"and tags.{names.TAG_STAGE} = '{names.STAGE_THRESHOLD}'")


class ReportError(ValueError):
    """Bad input to the report (unknown experiment, no threshold runs); the message says what to fix."""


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


# -- reading MLflow ------------------------------------------------------------------------------------

def _search_all(client: MlflowClient, experiment_id: str, max_results: int | None = None) -> list[Run]:
    """Every threshold-stage trial run of the experiment (search_runs is paged)."""
    runs: list[Run] = []
    token: str | None = None
    while True:
        page = client.search_runs([experiment_id], filter_string=_FILTER, max_results=max_results or 1000,
                                  page_token=token)
        runs.extend(page)
        token = page.token
        if not token or (max_results is not None and len(runs) >= max_results):
            return runs


def find_experiment(client: MlflowClient, name: str | None) -> Experiment:
    """The named experiment, or the only one holding threshold runs when no name is given."""
    if name is not None:
        experiment = client.get_experiment_by_name(name)
        if experiment is None:
            listed = ", ".join(sorted(e.name for e in client.search_experiments())) or "none"
            raise ReportError(f"unknown experiment {name!r} at {client.tracking_uri}; experiments: {listed}")
        return experiment
    experiments = client.search_experiments()
    with_runs = [e for e in experiments if _search_all(client, e.experiment_id, max_results=1)]
    if len(with_runs) == 1:
        return with_runs[0]
    if not with_runs:
        listed = ", ".join(sorted(e.name for e in experiments)) or "none"
        raise ReportError(f"no experiment at {client.tracking_uri} has threshold-stage runs (experiments: "
                          f"{listed}); run a threshold stage first, or pass --tracking-uri")
    listed = ", ".join(sorted(e.name for e in with_runs))
    raise ReportError(f"several experiments have threshold-stage runs ({listed}); pick one with --experiment")


def load_threshold_runs(
    client: MlflowClient, experiment: Experiment
) -> tuple[dict[RunKey, dict[str, History]], list[str]]:
    """(env_id, p, seed) -> metric -> History for every usable threshold-stage trial run, and notes.

    Runs with a method other than vanilla/subsample, or without the env/p/seed tags, are skipped with a
    ThresholdWarning (also returned as a note for the report); if one (env, p, seed) appears twice (a
    stage run again), the later run is kept.
    """
    notes: list[str] = []

    def note(text: str) -> None:
        notes.append(text)
        warnings.warn(text, ThresholdWarning, stacklevel=3)

    found = _search_all(client, experiment.experiment_id)
    if not found:
        raise ReportError(f"experiment {experiment.name!r} has no threshold-stage runs "
                          f"(tags {names.TAG_ROLE}={names.ROLE_TRIAL}, "
                          f"{names.TAG_STAGE}={names.STAGE_THRESHOLD})")
    chosen: dict[RunKey, Run] = {}
    for run in sorted(found, key=lambda r: r.info.start_time or 0):
        tags = run.data.tags
        missing = [t for t in (names.TAG_ENV, names.TAG_P, names.TAG_SEED) if t not in tags]
        if missing:
            note(f"run {run.info.run_id}: skipped, tag(s) {', '.join(missing)} missing")
            continue
        method = tags.get(names.TAG_METHOD, "subsample")
        if method not in THRESHOLD_METHODS:
            note(f"run {run.info.run_id}: skipped, method {method!r} is not one of "
                 f"{', '.join(THRESHOLD_METHODS)}")
            continue
        try:
            key = RunKey(tags[names.TAG_ENV], float(tags[names.TAG_P]), int(float(tags[names.TAG_SEED])))
        except ValueError:
            note(f"run {run.info.run_id}: skipped, tags {names.TAG_P}={tags[names.TAG_P]!r} / "
                 f"{names.TAG_SEED}={tags[names.TAG_SEED]!r} are not numbers")
            continue
        if key in chosen:
            note(f"env {key.env_id!r} p={key.p:g} seed={key.seed}: two runs "
                 f"({chosen[key].info.run_id}, {run.info.run_id}); using the later one")
        chosen[key] = run
    if not chosen:
        raise ReportError(f"experiment {experiment.name!r}: no usable threshold-stage runs (see warnings)")
    out: dict[RunKey, dict[str, History]] = {}
    for key, run in chosen.items():
        histories: dict[str, History] = {}
        for metric in STABILITY_METRICS:
            points = client.get_metric_history(run.info.run_id, metric)
            if points:
                histories[metric] = History(np.array([m.step for m in points], dtype=float),
                                            np.array([m.value for m in points], dtype=float))
        out[key] = histories
    return out, notes


# -- figures -------------------------------------------------------------------------------------------

def default_out_dir(experiment: str) -> Path:
    """Where a report goes unless told otherwise: ``reports/<experiment>``."""
    return Path("reports") / _file_stem(experiment)


def _file_stem(text: str) -> str:
    """A file-name-safe version of an env id or experiment name ("ALE/Pong-v5" -> "ALE_Pong-v5")."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "unnamed"


def mean_band(histories: Sequence[History], level: float = 0.95) -> tuple[np.ndarray, ...]:
    """Mean across seeds and a t-interval band at each env_step of the union grid.

    Each seed is linearly interpolated onto the sorted union of all seeds' env_steps, within its own
    range only. Band: mean +- t_{(1+level)/2, n-1} * sd / sqrt(n) over the n seeds present (n >= 2),
    a normal-theory band chosen over a per-point bootstrap because it is cheap and smooth enough to
    read; the verdicts themselves use the bootstrap. Returns (steps, mean, low, high), each shape (G,).
    """
    grid = np.unique(np.concatenate([h.steps for h in histories]))
    columns = []
    for h in histories:
        order = np.argsort(h.steps)
        s, v = h.steps[order], h.values[order]
        col = np.interp(grid, s, v)
        col[(grid < s[0]) | (grid > s[-1])] = np.nan
        columns.append(col)
    y = np.vstack(columns)
    n = np.sum(np.isfinite(y), axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns and n = 1 give NaN, as they should
        mean = np.nanmean(y, axis=0)
        half = stats.t.ppf((1 + level) / 2, np.maximum(n - 1, 1)) * np.nanstd(y, axis=0, ddof=1) / np.sqrt(n)
    half[n < 2] = np.nan
    return grid, mean, mean - half, mean + half


def _p_colors(p_values: Sequence[float]) -> dict[float, tuple[float, ...] | str]:
    """Baseline black; lower p from green to purple (viridis, its pale yellow end left out)."""
    below = sorted((p for p in p_values if p < BASELINE_P), reverse=True)
    cmap = plt.get_cmap("viridis")
    colors: dict[float, tuple[float, ...] | str] = {BASELINE_P: "black"}
    for i, p in enumerate(below):
        colors[p] = cmap(0.85 * (1.0 - i / max(len(below) - 1, 1)))
    return colors


def plot_curves(env_id: str, runs: Mapping[RunKey, Mapping[str, History]], path: Path) -> Path:
    """Six panels (one per stability metric) vs env_steps, one line per p: seed mean with a 95% t band."""
    p_values = sorted({k.p for k in runs}, reverse=True)
    colors = _p_colors(p_values)
    fig, axes = plt.subplots(2, 3, figsize=(15, 8), sharex=True)
    for ax, metric in zip(axes.flat, STABILITY_METRICS):
        for p in p_values:
            group = [m[metric] for k, m in runs.items() if k.p == p and metric in m and len(m[metric].steps)]
            if not group:
                continue
            steps, mean, low, high = mean_band(group)
            n = len(group)
            ax.plot(steps, mean, color=colors[p], lw=1.2, label=f"p = {p:g} (n={n})")
            ax.fill_between(steps, low, high, color=colors[p], alpha=0.15, lw=0)
        ax.set_title(metric)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("env_steps")
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"{env_id}: stability metrics, seed mean with 95% t band")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


_VERDICT_CODE = {Verdict.AGREES: 0, Verdict.DISAGREES: 1, Verdict.INSUFFICIENT: 2}
_VERDICT_CMAP = ListedColormap(["#4caf50", "#e53935", "#9e9e9e"])


def _cell_text(env: EnvThreshold, p: float, metric: str) -> str:
    """Effect sizes D/M of a cell: one for eval_return, level (L) and variability (V) otherwise."""
    verdict = env.verdicts[(p, metric)]
    if not any(math.isfinite(c.effect) for c in verdict.comparisons):
        return "n/a"
    if metric == EVAL_RETURN:
        return f"{verdict.comparisons[0].effect:+.2f}"
    return "\n".join(f"{c.criterion[0].upper()} {c.effect:+.2f}" for c in verdict.comparisons)


def plot_grid(env: EnvThreshold, path: Path) -> Path:
    """p-by-metric grid: green agrees, red does not, grey insufficient data; text = effect D/M."""
    codes = np.array([[_VERDICT_CODE[env.verdicts[(p, m)].verdict] for m in STABILITY_METRICS]
                      for p in env.p_values])
    fig, ax = plt.subplots(figsize=(11, 0.7 * len(env.p_values) + 2))
    ax.imshow(codes, cmap=_VERDICT_CMAP, vmin=-0.5, vmax=2.5, aspect="auto")
    for i, p in enumerate(env.p_values):
        for j, metric in enumerate(STABILITY_METRICS):
            ax.text(j, i, _cell_text(env, p, metric), ha="center", va="center", fontsize=8, color="white")
    labels = []
    for p in env.p_values:
        marks = (["p*"] if p == env.p_star else []) + (["paper"] if math.isclose(p, PAPER_P_STAR) else [])
        labels.append(f"p = {p:g}" + (f" ({', '.join(marks)})" if marks else ""))
    ax.set_yticks(range(len(env.p_values)), labels)
    ax.set_xticks(range(len(STABILITY_METRICS)), STABILITY_METRICS, rotation=20)
    ax.set_title(f"{env.env_id}: agreement with p = 1 (green agrees, red does not, grey insufficient); "
                 "text: effect D/M, |1| = tolerance edge", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# -- Markdown ------------------------------------------------------------------------------------------

def _fmt(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.4g}"


def summary_rows(analysis: ThresholdAnalysis) -> list[tuple[str, str, str, str]]:
    """(env, p*, first-breaking metric(s) with the p they break at, paper's p*) per environment."""
    rows = []
    for env in analysis.envs.values():
        if env.breaking_p is None:
            breaking = "none (all tested p agree)"
        elif env.limited_by_data:
            breaking = f"insufficient data at p = {env.breaking_p:g}"
        else:
            breaking = f"{', '.join(env.first_breaking)} (p = {env.breaking_p:g})"
        rows.append((env.env_id, f"{env.p_star:g}", breaking, f"{env.paper_p_star:g}"))
    return rows


def render_markdown(
    experiment: str, analysis: ThresholdAnalysis, figures: Mapping[str, tuple[Path, Path]], out_dir: Path,
    notes: Sequence[str] = (),
) -> str:
    """report.md text; figures: env_id -> (curves PNG, grid PNG), embedded relative to out_dir;
    notes: loader warnings, listed with the analysis warnings."""
    c = analysis.criteria
    lines = [f"# Threshold report: {experiment}", "",
             "p* is the smallest subsampling fraction p such that it and every larger tested p agree with "
             "p = 1 on all six stability metrics.", "",
             "| env | p* | breaks first below p* | paper's p* |", "|---|---|---|---|"]
    lines += [f"| {' | '.join(row)} |" for row in summary_rows(analysis)]
    lines += ["", "## How agreement is decided", "",
              f"Per seed: final eval_return = IQM over the last {c.return_window:.0%} of env_steps; for the "
              f"other metrics, over the last {c.stability_window:.0%}: level = mean, variability = "
              "std(diff(x)) / sqrt(2). D = difference of seed means (p minus p = 1; log ratio for "
              f"variability), CI = {c.confidence:.0%} two-sample percentile bootstrap over seeds "
              f"({c.n_resamples} resamples, seed {c.random_state}). "
              "sd = across-seed SD pooled within all p groups.",
              "",
              "| criterion | agrees iff | margin M |", "|---|---|---|",
              f"| eval_return final_iqm | CI low >= -M | max({c.return_tol:g} x abs(baseline mean), "
              f"{c.seed_tol:g} x sd) |",
              f"| level | -M <= CI low and CI high <= M | {c.seed_tol:g} x sd |",
              f"| variability | CI high <= M | max(log(1 + {c.variability_tol:g}), "
              f"{c.seed_tol:g} x sd(log V)) |",
              "", "A stability metric agrees iff its level and variability both agree. Effect = D / M "
              "(|1| is the tolerance edge).", ""]
    for env in analysis.envs.values():
        curves, grid = figures[env.env_id]
        seeds = ", ".join(f"p={p:g}: {n}" for p, n in sorted(env.n_seeds.items(), reverse=True))
        lines += [f"## {env.env_id}", "",
                  f"p* = {env.p_star:g} (paper: {env.paper_p_star:g}); seeds per p: {seeds}",
                  "", f"![curves]({curves.relative_to(out_dir).as_posix()})", "",
                  f"![agreement]({grid.relative_to(out_dir).as_posix()})", "",
                  "| p | metric | verdict | criterion | D | 95% CI | M | effect D/M |",
                  "|---|---|---|---|---|---|---|---|"]
        for p in env.p_values:
            for metric in STABILITY_METRICS:
                v = env.verdicts[(p, metric)]
                for comp in v.comparisons:
                    lines.append(f"| {p:g} | {metric} | {v.verdict.value} "
                                 f"| {comp.criterion} ({comp.verdict.value}) | {_fmt(comp.delta)} "
                                 f"| [{_fmt(comp.ci_low)}, {_fmt(comp.ci_high)}] "
                                 f"| {_fmt(comp.margin)} | {_fmt(comp.effect)} |")
        lines.append("")
    if notes or analysis.warnings:
        lines += ["## Warnings", ""] + [f"- {w}" for w in (*notes, *analysis.warnings)] + [""]
    return "\n".join(lines)


# -- the report ----------------------------------------------------------------------------------------

def write_report(
    experiment_name: str, tracking_uri: str, out_dir: Path, criteria: AgreementCriteria | None = None
) -> ReportResult:
    """Analyse the experiment's threshold-stage runs, write the files, log them to a new analysis run.

    Raises ReportError (unknown experiment, no threshold runs) or ThresholdError (e.g. no p = 1 runs).
    """
    client = MlflowClient(tracking_uri=tracking_uri)
    experiment = find_experiment(client, experiment_name)
    runs, notes = load_threshold_runs(client, experiment)
    analysis = analyse(runs, criteria)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures: dict[str, tuple[Path, Path]] = {}
    for env_id, env in analysis.envs.items():
        stem = _file_stem(env_id)
        env_runs = {k: v for k, v in runs.items() if k.env_id == env_id}
        figures[env_id] = (plot_curves(env_id, env_runs, out_dir / f"{stem}_curves.png"),
                           plot_grid(env, out_dir / f"{stem}_agreement.png"))
    report_path = out_dir / "report.md"
    report_path.write_text(render_markdown(experiment.name, analysis, figures, out_dir, notes))
    figure_paths = tuple(p for pair in figures.values() for p in pair)
    run = client.create_run(experiment.experiment_id, run_name="analysis",
                            tags={names.TAG_ROLE: names.ROLE_ANALYSIS,
                                  names.TAG_STAGE: names.STAGE_THRESHOLD})
    try:
        for path in (report_path, *figure_paths):
            client.log_artifact(run.info.run_id, str(path))
    except BaseException:
        client.set_terminated(run.info.run_id, status="FAILED")
        raise
    client.set_terminated(run.info.run_id)
    return ReportResult(experiment.name, {e: a.p_star for e, a in analysis.envs.items()}, report_path,
                        figure_paths, run.info.run_id, analysis)


def _print_summary(result: ReportResult) -> None:
    rows = [("env", "p*", "breaks first below p*", "paper")] + summary_rows(result.analysis)
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
    print(f"report: {result.report_path}")
    print(f"figures: {result.report_path.parent}")
    print(f"analysis run: {result.analysis_run_id} (experiment {result.experiment!r})")


def main(argv: Sequence[str] | None = None) -> int:
    """Command line; exit code 0 on success, 2 on bad input (message on stderr, no traceback)."""
    parser = argparse.ArgumentParser(prog="python -m study.report", description=__doc__.split("\n\n")[0])
    parser.add_argument("--experiment", help="MLflow experiment (default: the only one with threshold runs)")
    parser.add_argument("--tracking-uri", default=names.DEFAULT_TRACKING_URI,
                        help=f"MLflow tracking URI (default {names.DEFAULT_TRACKING_URI})")
    parser.add_argument("--out", type=Path, help="output folder (default reports/<experiment>)")
    args = parser.parse_args(argv)
    try:
        experiment = args.experiment
        if experiment is None:
            experiment = find_experiment(MlflowClient(tracking_uri=args.tracking_uri), None).name
        out = args.out or default_out_dir(experiment)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = write_report(experiment, args.tracking_uri, out)
    except (ReportError, ThresholdError) as err:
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
