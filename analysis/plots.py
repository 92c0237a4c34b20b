"""The report's figures: per environment the curves of every shown metric, and the p x metric verdict grid."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display (CI, Ray workers, ssh)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from scipy import stats  # noqa: E402

from analysis.criteria import union_grid  # noqa: E402
from analysis.model import BASELINE_P, PAPER_P_STAR, EnvResult, History, RunKey, SeedRun, Verdict  # noqa: E402
from trainables.ppo.metrics import (  # noqa: E402
    ENTROPY_SQUASHED, EVAL_RETURN, GRAD_COSINE_LAGS, GRAD_DESIGN_EFFECT, GRAD_NOISE_SCALE, GRAD_NOISE_SCALE_BLOCKS, KL,
    KL_AFTER, RETURN_MEAN, STABILITY_METRICS,
)

CURVE_EXTRAS: tuple[str, ...] = (RETURN_MEAN, KL_AFTER, ENTROPY_SQUASHED, GRAD_NOISE_SCALE, GRAD_NOISE_SCALE_BLOCKS,
                                 GRAD_DESIGN_EFFECT, GRAD_COSINE_LAGS[0])
"""Panels beside the six stability metrics, each when logged (the rest of the diagnostics are in the tables)."""


def mean_band(histories: Sequence[History], level: float = 0.9) -> tuple[np.ndarray, ...]:
    """Mean across seeds and a t-interval band at each env_step of the union grid.

    The seeds on their union grid (analysis.criteria.union_grid: each linearly interpolated within its own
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
    shown = dict.fromkeys((*STABILITY_METRICS, *(m for m in CURVE_EXTRAS if m in present)))
    return tuple(shown)


def panel_title(metric: str, kl_estimate: str) -> str:
    """A curves panel's title: what is judged, and for the KL estimates which one is."""
    if metric == KL and kl_estimate != KL:
        return f"{KL} (not judged: the paper's estimate, depends on the step count)"
    if metric == kl_estimate and metric != KL:
        return f"{metric} (judged as {KL})"
    return metric + ("" if metric in STABILITY_METRICS else " (not judged)")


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
        ax.set_title(panel_title(metric, env.kl_estimate), fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(metrics):]:
        ax.set_visible(False)
    for i, ax in enumerate(axes.flat[:len(metrics)]):
        if i + cols >= len(metrics):  # nothing shown below it: it carries the env_steps axis
            ax.tick_params(labelbottom=True)
            ax.set_xlabel("env_steps")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(f"{env.env_id}: seed mean with {level * 100:g}% t band; shaded: learning window (blue), "
                 "tail window (grey)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


VERDICT_COLORS: dict[Verdict, str] = {
    Verdict.EQUIVALENT: "#4caf50", Verdict.DIFFERENT: "#e53935",
    Verdict.INCONCLUSIVE: "#ffb300", Verdict.INSUFFICIENT: "#9e9e9e", Verdict.NOT_DECIDABLE: "#90caf9",
}
"""The grid's verdict colours."""
_VERDICT_CODE = {v: i for i, v in enumerate(VERDICT_COLORS)}


def grid_metrics(env: EnvResult) -> tuple[str, ...]:
    """The metrics the verdict grid shows: every metric that has a verdict, in the analysis' order."""
    seen: dict[str, None] = {}
    for _, metric in env.verdicts:
        seen.setdefault(metric, None)
    return tuple(seen)


def plot_grid(env: EnvResult, path: Path) -> Path:
    """p-by-metric grid in the verdict colours; text: deciding criterion and estimate / margin; a black
    line under each metric's own threshold (its per-metric p*), a thick one under the all-metric p*."""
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
    for j, metric in enumerate(metrics):  # the metric's own threshold: below its p* row
        walk = env.per_metric.get(metric)
        if walk is not None and walk.p_star in env.p_values:
            i = env.p_values.index(walk.p_star)
            ax.plot([j - 0.5, j + 0.5], [i + 0.5, i + 0.5], color="black", lw=2.5)
    if env.p_star in env.p_values:
        i = env.p_values.index(env.p_star)
        ax.axhline(i + 0.5, color="black", lw=1.0, ls="--")
    labels = []
    for p in env.p_values:
        marks = (["p*"] if p == env.p_star else []) + (["stop"] if p == env.stop_p else []) \
            + (["paper"] if math.isclose(p, PAPER_P_STAR) else [])
        labels.append(f"p = {p:g}" + (f" ({', '.join(marks)})" if marks else ""))
    ax.set_yticks(range(len(env.p_values)), labels)
    ax.set_xticks(range(len(metrics)), metrics, rotation=20)
    ax.legend(handles=[Patch(color=c, label=v.value) for v, c in VERDICT_COLORS.items()],
              loc="upper center", bbox_to_anchor=(0.5, -0.3), ncol=5, fontsize=8, frameon=False)
    ax.set_title(f"{env.env_id}: verdict against p = 1 (text: deciding criterion, estimate in margins M);\n"
                 "bar: each metric's own threshold, dashed: the all-metric p*", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path



def plot_dose(env: EnvResult, dose, path: Path) -> Path:  # type: ignore[no-untyped-def]
    """One panel per metric (its deciding criterion of the dose-response fit, :mod:`analysis.dose`): the
    per-seed effects against p, the AIC-averaged fit with its pointwise band, the margin on the harmful
    side(s), and the tolerated drop."""
    from analysis.criteria import SCALE_RATIO

    metrics = [m for m in grid_metrics(env) if m in dose.per_metric]
    rows, cols = _grid_shape(max(len(metrics), 1))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax in axes.flat[len(metrics):]:
        ax.axis("off")
    for ax, metric in zip(axes.flat, metrics):
        md = dose.per_metric[metric]
        r = next((c for c in md.criteria if c.criterion == md.criterion), None)
        if r is None or not r.decidable:
            ax.set_title(f"{metric}: not decidable", fontsize=9)
            ax.axis("off")
            continue
        spec, values = env.criterion_values[(metric, r.criterion)]
        base = np.asarray(values.get(1.0, np.zeros(0)), dtype=float)
        for p, x in sorted(values.items()):
            x = np.asarray(x, dtype=float)
            if spec.scale == SCALE_RATIO:
                y = np.log(np.where(x > 0, x, np.nan) / np.mean(base)) if np.mean(base) > 0 else x * np.nan
            else:
                y = x - np.mean(base)
            ax.scatter(np.full(x.size, p), y / r.margin, s=8, color="0.45", alpha=0.6, lw=0)
        p_curve = 1.0 - np.asarray(r.curve_d)
        ax.plot(p_curve, np.asarray(r.curve_effect) / r.margin, color="C0", lw=1.5, label="fit (AIC average)")
        ax.fill_between(p_curve, np.clip(np.asarray(r.curve_low) / r.margin, -10, 10),
                        np.clip(np.asarray(r.curve_high) / r.margin, -10, 10), color="C0", alpha=0.2,
                        label=f"bound (one-sided {r.alpha:.3g})")
        if r.harm.value in ("both", "increase"):
            ax.axhline(1.0, color="C3", lw=1, ls="--")
        if r.harm.value in ("both", "decrease"):
            ax.axhline(-1.0, color="C3", lw=1, ls="--")
        ax.axvline(r.p_model, color="black", lw=1, ls=":", label=f"p_model {r.p_model:g}")
        ax.invert_xaxis()
        ax.set_ylim(-4, 4)
        ax.set_xlabel("p")
        ax.set_ylabel("effect / margin")
        ax.set_title(f"{metric} {r.criterion}", fontsize=9)
        ax.legend(fontsize=6, loc="best")
    fig.suptitle(f"{env.env_id}: each metric's deciding criterion across p (dashed: the margin)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
