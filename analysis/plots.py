"""The report's figures: per environment the curves (the six judged metrics first), the control arms' curves,
the p x metric verdict grid and the dose-response panels."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display (CI, Ray workers, ssh)
import matplotlib.lines  # noqa: E402
import matplotlib.patches  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from scipy import stats  # noqa: E402

from analysis.criteria import union_grid  # noqa: E402
from analysis.model import BASELINE_P, PAPER_P_STAR, EnvResult, History, RunKey, SeedRun, Verdict  # noqa: E402
from trainables.ppo.metrics import (  # noqa: E402
    CRITIC_LOSS, ENTROPY_SQUASHED, EVAL_RETURN, KL, KL_AFTER, RETURN_MEAN, STABILITY_METRICS,
)



# -- figures -------------------------------------------------------------------------------------------

P_CMAP = "viridis"
"""The p colours: a perceptual sequential map (viridis, its pale yellow end left out): the largest p below
1 darkest, the lowest p lightest; the baseline p = 1 is black."""
P_DASHES: tuple[object, ...] = ("-", (0, (5, 1.5)))
"""Adjacent p alternate between these line styles, so two neighbours differ in more than a shade."""


def p_colors(p_values: Sequence[float]) -> dict[float, tuple[float, ...] | str]:
    """Baseline black; the lower p evenly spaced along viridis from 0 to 0.9, by rank (not by value), so up
    to ten groups stay apart (tests/test_report.py checks the colour distance)."""
    below = sorted((p for p in p_values if p < BASELINE_P), reverse=True)
    cmap = plt.get_cmap(P_CMAP)
    colors: dict[float, tuple[float, ...] | str] = {BASELINE_P: "black"}
    for i, p in enumerate(below):
        colors[p] = cmap(0.9 * i / max(len(below) - 1, 1))
    return colors


_p_colors = p_colors  # the earlier private name


def p_dash(p: float, p_values: Sequence[float]) -> object:
    """The line style of p: solid for p = 1, then alternating down the sorted p (:data:`P_DASHES`)."""
    order = sorted(set(p_values) | {BASELINE_P}, reverse=True)
    return P_DASHES[order.index(p) % len(P_DASHES)] if p in order else "-"


UNJUDGED_CURVES: tuple[str, ...] = (RETURN_MEAN, KL, KL_AFTER, ENTROPY_SQUASHED)
"""Panels after the six judged metrics, each when logged and not itself judged (the gradient diagnostics
are in the report's mechanism tables)."""
CURVE_EXTRAS = UNJUDGED_CURVES  # the earlier name


def curve_metrics(runs: Mapping[RunKey, SeedRun], kl_estimate: str = KL_AFTER) -> tuple[str, ...]:
    """The histories the curves plot shows: the six judged metrics first, in the grid's order, the kl
    criteria's panel being the estimate judged (``kl_estimate``, e.g. kl_after), then the unjudged ones
    logged (return_mean, the other KL estimate, entropy_squashed)."""
    present = {m for run in runs.values() for m in run.histories}
    judged = tuple(kl_estimate if m == KL else m for m in STABILITY_METRICS)
    shown = dict.fromkeys((*judged, *(m for m in UNJUDGED_CURVES if m in present and m not in judged)))
    return tuple(shown)


def panel_title(metric: str, kl_estimate: str) -> str:
    """A curves panel's title: what is judged, and for the KL estimates which one is."""
    if metric == KL and kl_estimate != KL:
        return f"{KL} (not judged: the paper's in-update estimate)"
    if metric == kl_estimate and metric != KL:
        return f"{metric} (judged as {KL})"
    return metric + ("" if metric in STABILITY_METRICS else " (not judged)")


def _grid_shape(n: int, columns: int = 3) -> tuple[int, int]:
    """(rows, columns) holding n panels: every metric gets a panel, none is dropped."""
    cols = min(columns, max(n, 1))
    return math.ceil(n / cols), cols


PANEL_MARGINS_IN = {"left": 0.8, "right": 0.25, "top": 0.5, "row_gap": 0.5, "col_gap": 0.75, "axis": 0.55,
                    "legend_row": 0.2}
"""The panel figures' margins in inches, set once (:func:`panel_layout`): room for the suptitle, each
panel's title, the y tick labels between columns, the bottom row's x tick labels and label, and the
legend's rows under them."""


def panel_layout(fig, rows: int, cols: int, legend_rows: int, **inches: float) -> float:  # type: ignore[no-untyped-def]
    """Place the panels of ``fig`` (a rows x cols grid) with :data:`PANEL_MARGINS_IN` (``inches``: the
    margins a figure needs otherwise) and return the legend's bottom edge in figure coordinates. Fixed
    margins instead of constrained layout, which measures every tick label of every panel two or three
    times per save: 43% of the curves figure's time (2.3 CPU-s instead of 1.3 s for CartPole-v1's committed
    study)."""
    m = {**PANEL_MARGINS_IN, **inches}
    width, height = fig.get_size_inches()
    bottom = m["axis"] + m["legend_row"] * legend_rows + 0.1
    panel_w = (width - m["left"] - m["right"] - (cols - 1) * m["col_gap"]) / cols
    panel_h = (height - m["top"] - bottom - (rows - 1) * m["row_gap"]) / rows
    fig.subplots_adjust(left=m["left"] / width, right=1 - m["right"] / width, top=1 - m["top"] / height,
                        bottom=bottom / height, wspace=m["col_gap"] / panel_w, hspace=m["row_gap"] / panel_h)
    return 0.08 / height


def panel_suptitle(fig, text: str) -> None:  # type: ignore[no-untyped-def]
    """The title of a figure :func:`panel_layout` places: 0.1 inch below the top edge, in the top margin."""
    fig.suptitle(text, fontsize=10, y=1 - 0.1 / fig.get_size_inches()[1], va="top")


def _legend_rows(entries: int, ncol: int) -> int:
    return math.ceil(entries / max(ncol, 1))


def smooth(values: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average over ``width`` points (odd; NaN points left out of each average, a point
    with no finite neighbour stays NaN); width 1 returns the values."""
    values = np.asarray(values, dtype=float)
    if width <= 1 or values.size == 0:
        return values.copy()
    half = width // 2
    finite = np.isfinite(values)
    filled = np.where(finite, values, 0.0)
    sums = np.convolve(filled, np.ones(2 * half + 1), mode="same")
    counts = np.convolve(finite.astype(float), np.ones(2 * half + 1), mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


SMOOTH_FRACTION = 0.04
"""The curves' moving average spans this fraction of a line's points (odd, at least 1: no smoothing of
short series such as the evaluations)."""


def smooth_width(n_points: int) -> int:
    """The moving-average width for a line of ``n_points`` (:data:`SMOOTH_FRACTION`, odd)."""
    w = round(SMOOTH_FRACTION * n_points)
    return max(1, w + (w % 2 == 0)) if w >= 2 else 1


RATIO_METRICS: tuple[str, ...] = (KL, KL_AFTER, CRITIC_LOSS)
"""Positive quantities judged as ratios (kl as a ratio of means, critic_loss of geometric means): drawn on
a log axis, where a factor is a fixed distance, when every value is > 0."""


def log_axis(metric: str, histories: Sequence[History]) -> bool:
    """Whether a panel of ``metric`` is drawn on a log axis: a ratio metric with every value > 0."""
    return metric in RATIO_METRICS and is_positive(histories)


def is_positive(histories: Sequence[History]) -> bool:
    """Whether every finite value of these histories is > 0."""
    vals = [np.asarray(h.values, dtype=float) for h in histories]
    vals = [v[np.isfinite(v)] for v in vals]
    return any(v.size for v in vals) and all(bool(np.all(v > 0)) for v in vals if v.size)


def mean_band(histories: Sequence[History], level: float = 0.9, log: bool = False) -> tuple[np.ndarray, ...]:
    """Mean across seeds and a t-interval band at each env_step of the union grid.

    The seeds on their union grid (analysis.criteria.union_grid: each linearly interpolated within its own
    range only, non-finite values dropped). Band: mean +- t_{(1+level)/2, n-1} sd / sqrt(n) over the n
    seeds present (n >= 2). ``log``: the same on log(values), returned exponentiated (geometric mean and a
    band that stays positive). Returns (steps, mean, low, high), each shape (G,).
    """
    grid, y = union_grid(histories)
    if log:
        with np.errstate(invalid="ignore", divide="ignore"):
            y = np.log(np.where(y > 0, y, np.nan))
    n = np.sum(np.isfinite(y), axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns and n = 1 give NaN, as they should
        mean = np.nanmean(y, axis=0)
        half = stats.t.ppf((1 + level) / 2, np.maximum(n - 1, 1)) * np.nanstd(y, axis=0, ddof=1) / np.sqrt(n)
    half[n < 2] = np.nan
    if log:
        return grid, np.exp(mean), np.exp(mean - half), np.exp(mean + half)
    return grid, mean, mean - half, mean + half


def _steps_label(x: float, _pos: object = None) -> str:
    return "0" if x == 0 else f"{x / 1e6:g}M" if abs(x) >= 1e6 else f"{x / 1e3:g}k"


def margin_lines(env: EnvResult, metric: str) -> list[tuple[str, float, float, tuple[float, ...]]]:
    """Where each level criterion of ``metric`` (a judged metric name: ``kl`` for the kl criteria) puts its
    margin on the data scale: (criterion, window start, window end, y values) with the y values the
    baseline's window level moved by the margin on each harmful side (a difference: +- margin; the ratio
    scales: x or / the factor; the baseline level: the seed mean, for critic_loss's log scale the
    geometric mean). Variability criteria are on another scale and are not drawn."""
    from analysis.criteria import SCALE_DIFFERENCE, SCALE_LOG_RATIO

    out = []
    for (m, name), (spec, values) in env.criterion_values.items():
        if m != metric or name.startswith("variability") or not math.isfinite(spec.margin) or spec.margin <= 0:
            continue
        span = env.windows.get(spec.window)
        base = np.asarray(values.get(BASELINE_P, ()), dtype=float)
        base = base[np.isfinite(base)]
        if span is None or not base.size:
            continue
        if spec.scale == SCALE_LOG_RATIO:
            center, up, down = math.exp(base.mean()), math.exp(spec.margin), math.exp(-spec.margin)
            ys = {"increase": (center * up,), "decrease": (center * down,)}
        elif spec.scale == SCALE_DIFFERENCE:
            center = float(base.mean())
            ys = {"increase": (center + spec.margin,), "decrease": (center - spec.margin,)}
        else:  # ratio of means
            center = float(base.mean())
            ys = {"increase": (center * math.exp(spec.margin),), "decrease": (center * math.exp(-spec.margin),)}
        harm = spec.harm.value
        chosen = ys["increase"] + ys["decrease"] if harm == "both" else ys.get(harm, ())
        out.append((name, span.start, span.end, tuple(y for y in chosen if math.isfinite(y))))
    return out


def _finish_panel(ax, env, metric: str, log: bool) -> None:  # type: ignore[no-untyped-def]
    """What every curve panel ends with: the random policy's return on eval_return, the log axis, the
    title and grid, env_steps tick labels."""
    if metric == EVAL_RETURN:
        ax.axhline(env.facts.random_return, color="tab:red", lw=0.8, ls=":", label="random policy")
    if log:
        ax.set_yscale("log")
    ax.set_title(panel_title(metric, env.kl_estimate) + (" (log axis)" if log else ""), fontsize=9, y=1.0)
    ax.grid(alpha=0.3)
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(_steps_label))


def _draw_curves(ax, groups, level: float, log: bool) -> None:  # type: ignore[no-untyped-def]
    """Each group (label, histories, colour, dash): the smoothed seed mean and the raw t band."""
    for label, histories, color, dash in groups:
        steps, mean, low, high = mean_band(histories, level, log=log)
        width = smooth_width(steps.size)
        if log:
            with np.errstate(invalid="ignore", divide="ignore"):
                line = np.exp(smooth(np.log(mean), width))
        else:
            line = smooth(mean, width)
        ax.fill_between(steps, low, high, color=color, alpha=0.10, lw=0)
        ax.plot(steps, line, color=color, lw=1.3, ls=dash, label=label)


def plot_curves(env: EnvResult, runs: Mapping[RunKey, SeedRun], path: Path, level: float) -> Path:
    """:func:`curves_figure` written to ``path``."""
    fig = curves_figure(env, runs, level)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def curves_figure(env: EnvResult, runs: Mapping[RunKey, SeedRun], level: float):  # type: ignore[no-untyped-def]
    """The six judged metrics first (the kl criteria's panel is the estimate judged), then the unjudged
    ones logged, vs env_steps, one line per p: the seed mean smoothed lightly (:data:`SMOOTH_FRACTION`)
    over the raw (unsmoothed) t band at ``level``. The
    judged windows shaded (learning blue, tail grey, final return's window red), each level criterion's
    margin around the baseline's window level drawn dashed over its window. Log axis: the ratio metrics
    (:data:`RATIO_METRICS`) where every value is > 0, with the geometric mean and band."""
    metrics = curve_metrics(runs, env.kl_estimate)
    p_values = sorted({k.p for k in runs}, reverse=True)
    colors = p_colors(p_values)
    rows, cols = _grid_shape(len(metrics))
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.4 * rows + 0.6), sharex=True, squeeze=False)
    learning, tail, final = env.windows.get("learning"), env.windows.get("tail"), env.windows.get("final")
    for ax, metric in zip(axes.flat, metrics):
        judged = (KL if metric == env.kl_estimate else None if metric == KL
                  else metric if metric in STABILITY_METRICS else None)
        if judged == EVAL_RETURN:
            if final is not None:
                ax.axvspan(final.start, final.end, color="tab:red", alpha=0.08, lw=0)
        elif judged is not None:
            if learning is not None:
                ax.axvspan(learning.start, learning.end, color="tab:blue", alpha=0.07, lw=0)
            if tail is not None:
                ax.axvspan(tail.start, tail.end, color="grey", alpha=0.12, lw=0)
        everything = [run.histories[metric] for run in runs.values() if metric in run.histories]
        log = log_axis(metric, everything)
        groups = []
        for p in p_values:
            group = [run.histories[metric] for k, run in runs.items()
                     if k.p == p and metric in run.histories and len(run.histories[metric].steps)]
            if group:
                groups.append((f"p = {p:g} (n={len(group)})", group, colors[p], p_dash(p, p_values)))
        _draw_curves(ax, groups, level, log)
        if judged is not None:
            for i, (_, start, end, ys) in enumerate(margin_lines(env, judged)):
                for y in ys:
                    ax.plot([start, end], [y, y], color="black", lw=1.0, ls=(0, (2, 2)),
                            label="margin" if i == 0 and y == ys[0] else None)
        _finish_panel(ax, env, metric, log)
    for ax in axes.flat[len(metrics):]:
        ax.set_visible(False)
    for i, ax in enumerate(axes.flat[:len(metrics)]):
        if i + cols >= len(metrics):  # nothing shown below it: it carries the env_steps axis
            ax.tick_params(labelbottom=True)
            ax.set_xlabel("env_steps")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    extra = [Patch(color="tab:blue", alpha=0.2, label="learning window"),
             Patch(color="grey", alpha=0.3, label="tail window"),
             Patch(color="tab:red", alpha=0.2, label="final-return window")]
    ncol = min(len(labels) + 3, 7)
    below = panel_layout(fig, rows, cols, _legend_rows(len(labels) + 3, ncol))
    fig.legend(handles + extra, labels + [h.get_label() for h in extra], loc="lower center",
               bbox_to_anchor=(0.5, below), ncol=ncol, fontsize=8, frameon=False)
    panel_suptitle(fig, f"{env.env_id}: seed mean per p, smoothed over {SMOOTH_FRACTION:.0%} of the points, over "
                        f"the raw {level * 100:.3g}% t band; dashed black: each level criterion's margin around p = 1")
    return fig


ARM_DASHES: dict[str, object] = {"subsample": "-", "steps_matched": (0, (5, 1.5)), "resampled": (0, (1, 1.2))}
"""The control-arm figure's line style per arm (colour: its p)."""


def plot_arms(env: EnvResult, runs: Mapping[RunKey, SeedRun], arms: Mapping[str, Mapping[RunKey, SeedRun]],
              path: Path, level: float) -> Path | None:
    """The control arms beside the compared arm: the six judged metrics' curves for p = 1 and, at each p
    where a control arm ran, subsample and every control arm there (colour: p as in the curves; line
    style: the arm). None when no control arm ran."""
    arm_ps = sorted({k.p for group in arms.values() for k in group if k.env_id == env.env_id and k.p < BASELINE_P},
                    reverse=True)
    if not arm_ps:
        return None
    metrics = tuple(env.kl_estimate if m == KL else m for m in STABILITY_METRICS)
    colors = p_colors(sorted({k.p for k in runs}, reverse=True))
    rows, cols = _grid_shape(len(metrics))
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.4 * rows + 0.6), sharex=True, squeeze=False)
    for ax, metric in zip(axes.flat, metrics):
        groups = []
        base = [r.histories[metric] for k, r in runs.items() if k.p == BASELINE_P and metric in r.histories]
        if base:
            groups.append((f"p = 1 (n={len(base)})", base, "black", "-"))
        for p in arm_ps:
            for arm, group in (("subsample", runs), *sorted(arms.items())):
                hs = [r.histories[metric] for k, r in group.items()
                      if k.env_id == env.env_id and k.p == p and metric in r.histories]
                if hs:
                    groups.append((f"p = {p:g} {arm} (n={len(hs)})", hs, colors.get(p, "tab:gray"),
                                   ARM_DASHES.get(arm, "-.")))
        everything = [h for _, hs, _, _ in groups for h in hs]
        log = log_axis(metric, everything)
        _draw_curves(ax, groups, level, log)
        _finish_panel(ax, env, metric, log)
    for ax in axes.flat[len(metrics):]:
        ax.set_visible(False)
    for ax in axes.flat[(rows - 1) * cols:]:
        ax.set_xlabel("env_steps")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    ncol = min(len(labels), 4)
    below = panel_layout(fig, rows, cols, _legend_rows(len(labels), ncol))
    fig.legend(handles, labels, loc="lower center", bbox_to_anchor=(0.5, below), ncol=ncol, fontsize=8,
               frameon=False)
    panel_suptitle(fig, f"{env.env_id}: the control arms at their p beside subsample and p = 1 (seed mean, "
                        f"smoothed, over the raw {level * 100:.3g}% t band; not judged)")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


VERDICT_COLORS: dict[Verdict, str] = {
    Verdict.EQUIVALENT: "#4caf50", Verdict.DIFFERENT: "#e53935",
    Verdict.INCONCLUSIVE: "#ffb300", Verdict.INSUFFICIENT: "#9e9e9e", Verdict.NOT_DECIDABLE: "#90caf9",
}
"""The grid's verdict colours."""
UNADJUSTED_COLOR = "#f4a7a5"
"""A 'different' that holds without adjustment only (not after the Holm correction): pale red, hatched."""
_VERDICT_CODE = {v: i for i, v in enumerate(VERDICT_COLORS)}
_UNADJUSTED_CODE = len(VERDICT_COLORS)
P_STAR_COLOR = "#1f3bd1"
"""The all-metric p* line of the verdict grid."""


def grid_metrics(env: EnvResult) -> tuple[str, ...]:
    """The metrics the verdict grid shows: every metric that has a verdict, in the analysis' order."""
    seen: dict[str, None] = {}
    for _, metric in env.verdicts:
        seen.setdefault(metric, None)
    return tuple(seen)


def unadjusted(verdict) -> bool:  # type: ignore[no-untyped-def]
    """Whether a metric's 'different' holds without adjustment only (its deciding criterion not shown
    different after the Holm correction of the fixed sequences)."""
    return verdict.verdict == Verdict.DIFFERENT and not verdict.deciding.different_holm


def effect_text(c) -> str:  # type: ignore[no-untyped-def]
    """A criterion's estimate against its margin for a grid cell: a factor for the ratio scales
    ('x1.19 of 1.5'), else the difference and the margin ('+0.078 of 0.15')."""
    from analysis.criteria import SCALE_DIFFERENCE

    if not (math.isfinite(c.estimate) and math.isfinite(c.margin)):
        return "n/a"
    if c.scale == SCALE_DIFFERENCE:
        return f"{c.estimate:+.3g} of {c.margin:.3g}"
    return f"x{math.exp(c.estimate):.3g} of x{math.exp(c.margin):.3g}"


def grid_cell_text(v) -> str:  # type: ignore[no-untyped-def]
    """A grid cell: the deciding criterion (marked when 'different' holds without adjustment only), its
    estimate against the margin, the seeds at p / at 1."""
    c = v.deciding
    return (f"{c.name}" + (" (unadjusted)" if unadjusted(v) else "") + f"\n{effect_text(c)}"
            f"\nseeds {c.n_p} / {c.n_baseline}")


def grid_row_labels(env: EnvResult) -> list[str]:
    """The grid's row labels: p, its seeds, and whether it is p*, the stop or the paper's p."""
    labels = []
    for p in env.p_values:
        marks = (["p*"] if p == env.p_star else []) + (["stop"] if p == env.stop_p else []) \
            + (["paper"] if math.isclose(p, PAPER_P_STAR) else [])
        labels.append(f"p = {p:g}, {env.n_seeds.get(p, 0)} seeds" + (f" ({', '.join(marks)})" if marks else ""))
    return labels


def plot_grid(env: EnvResult, path: Path) -> Path:
    """:func:`grid_figure` written to ``path``."""
    fig = grid_figure(env)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def grid_figure(env: EnvResult):  # type: ignore[no-untyped-def]
    """p-by-metric grid in the verdict colours (an unadjusted 'different' pale and hatched); text: deciding
    criterion, estimate against the margin and the seeds (p / 1); a black bar under each metric's own
    threshold (at the top edge when it is p = 1), the all-metric p* as a dashed blue line (the same)."""
    metrics = grid_metrics(env)
    codes = np.array([[(_UNADJUSTED_CODE if unadjusted(env.verdicts[(p, m)])
                        else _VERDICT_CODE[env.verdicts[(p, m)].verdict]) for m in metrics] for p in env.p_values],
                     dtype=float).reshape(len(env.p_values), len(metrics))
    fig, ax = plt.subplots(figsize=(1.9 * len(metrics) + 2.5, 0.9 * max(len(env.p_values), 1) + 2.6),
                           layout="constrained")
    palette = [*VERDICT_COLORS.values(), UNADJUSTED_COLOR]
    ax.imshow(codes, cmap=ListedColormap(palette), vmin=-0.5, vmax=len(palette) - 0.5, aspect="auto")
    for i, p in enumerate(env.p_values):
        for j, metric in enumerate(metrics):
            v = env.verdicts[(p, metric)]
            if unadjusted(v):
                ax.add_patch(matplotlib.patches.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch="///",
                                                          edgecolor="#c62828", lw=0))
            ax.text(j, i, grid_cell_text(v), ha="center", va="center", fontsize=6.5, color="black")

    def row_edge(p_star: float) -> float | None:
        """The y of the edge under p_star's row; the top edge for p = 1 (no p below 1 equivalent)."""
        if p_star >= BASELINE_P:
            return -0.5
        return env.p_values.index(p_star) + 0.5 if p_star in env.p_values else None

    for j, metric in enumerate(metrics):  # the metric's own threshold: below its p* row
        walk = env.per_metric.get(metric)
        y = row_edge(walk.p_star) if walk is not None else None
        if y is not None:
            ax.plot([j - 0.5, j + 0.5], [y, y], color="black", lw=3, solid_capstyle="butt", zorder=3, clip_on=False)
    ax.set_xlim(-0.5, len(metrics) - 0.5)
    ax.set_ylim(len(env.p_values) - 0.5, -0.5)  # the lines outside the cells (clip_on=False) leave it as is
    y = row_edge(env.p_star)
    if y is not None:
        y = y - 0.07 if y == -0.5 else y  # on the top edge: just above it, clear of the bars there
        ax.plot([-0.5, len(metrics) - 0.5], [y, y], color=P_STAR_COLOR, lw=2.2, ls=(0, (4, 2)), zorder=4,
                clip_on=False)
        ax.text(len(metrics) - 0.45, y, f"p* = {env.p_star:g}", color=P_STAR_COLOR, fontsize=8, va="center",
                ha="left", fontweight="bold", clip_on=False)
        ax.set_ylim(len(env.p_values) - 0.5, -0.5)
    ax.set_yticks(range(len(env.p_values)), grid_row_labels(env))
    ax.set_xticks(range(len(metrics)), metrics, rotation=20)
    handles = [Patch(color=c, label=v.value) for v, c in VERDICT_COLORS.items()]
    handles.append(Patch(facecolor=UNADJUSTED_COLOR, edgecolor="#c62828", hatch="///",
                         label="different without adjustment only"))
    handles.append(matplotlib.lines.Line2D([], [], color="black", lw=3, label="bar: each metric's own threshold"))
    handles.append(matplotlib.lines.Line2D([], [], color=P_STAR_COLOR, lw=2, ls=(0, (4, 2)),
                                           label=f"dashed: p* = {env.p_star:g} (all metrics)"))
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=7.5, frameon=False)
    top = " (on the top edge: p = 1, no p below 1 equivalent)" if env.p_star >= BASELINE_P else ""
    ax.set_title(f"{env.env_id}: verdict against p = 1 ({env.n_seeds.get(BASELINE_P, 0)} seeds); text: deciding "
                 f"criterion, estimate of margin, seeds p / 1;\nline under the last equivalent p{top}", fontsize=9, pad=14)
    return fig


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
            ax.set_title(f"{metric}: not decidable", fontsize=9, y=1.0)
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
        ax.set_title(f"{metric} {r.criterion}", fontsize=9, y=1.0)
        ax.legend(fontsize=6, loc="best")
    panel_suptitle(fig, f"{env.env_id}: each metric's deciding criterion across p (dashed: the margin)")
    panel_layout(fig, rows, cols, 0, left=0.75, col_gap=0.85, row_gap=0.75, top=0.55)  # each panel: x and y labels
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
