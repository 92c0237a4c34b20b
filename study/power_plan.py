"""The dry run's power plan: before a day is spent, what seeds each open criterion needs at each p,
what that costs in env steps and hours here, and whether the threshold stage's budget covers it.

Where the figures come from, first found first (``plan_source``):

1. ``--plan-from PATH``: a folder or file with a ``summary.json`` (``results/hopper``), or a study archive
   (``results/hopper/archive``, ``python -m records.archive``), re-analysed with this study's margins,
   looks and seeds maximum;
2. the study's own MLflow store (an existing sqlite file) when its threshold stage has runs (its first
   wave), re-analysed the same way;
3. the committed study of the same environment (``results/<env>/summary.json``).

Per p and open criterion (inconclusive or insufficient), the design figure: seeds per side for 80% power to
show equivalent if the true difference is 0 (``seeds_needed_design``, the figure the settleability rule
uses), with the plug-in figure at the observed difference beside it. A p is settled by giving it and p = 1
the largest design figure of its open criteria, rounded up to the seeds plan's waves; the p's control arms
(``arm_p_grid``) get the same seeds, as the stage's waves give them. The cost is those seed runs x the
per-seed budget in whole rollouts; the hours are at the committed record's measured rate of its threshold
stage (its env steps over its wall time) when the figures come from a committed study or an archive with a
record beside it, else at the dry run's own estimate.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from study.spec import SpecError, StudySpec, steps_text

OPEN_VERDICTS = ("inconclusive", "insufficient")
SHOWN = 5
"""Open criteria named per p (the largest figures first)."""
PAPER_P = 0.75
RESULTS = Path(__file__).resolve().parents[1] / "results"


@dataclass
class PlanSource:
    """The figures a power plan reads: one environment's summary (summary.json's ``envs[env_id]``)."""

    where: str
    """Where they came from, as the plan's first line says it."""
    env: dict[str, Any]
    rate: float | None = None
    """Env steps per second of a threshold stage measured where the figures came from (None: unknown)."""
    rate_where: str = ""
    notes: list[str] = field(default_factory=list)


def _shown(path: Path) -> str:
    """A path as the plan prints it: from the repository root when it lies in it (results/hopper/...), so
    that a saved dry run (results/*/run/dry_run_extend.txt) names no folder outside the repository."""
    try:
        return str(Path(path).resolve().relative_to(RESULTS.parent))
    except ValueError:
        return str(path)


def _record_rate(record_path: Path) -> tuple[float | None, str]:
    """A committed record's threshold-stage env steps per second (its env steps over its wall time)."""
    try:
        record = json.loads(record_path.read_text())
    except (OSError, ValueError):
        return None, ""
    stage = next((s for s in record.get("stages", []) if s.get("stage") == "threshold"), None)
    if not stage or not stage.get("wall_time_s") or not stage.get("env_steps"):
        return None, ""
    rate = stage["env_steps"] / stage["wall_time_s"]
    return rate, f"{rate:,.0f} env steps/s, measured over the threshold stage of {_shown(record_path)}"


def _from_summary(path: Path, env_id: str) -> PlanSource:
    summary = json.loads(path.read_text())
    envs = summary.get("envs", {})
    if env_id not in envs:
        raise SpecError(f"--plan-from: {path} has no results for {env_id} (it has {', '.join(envs) or 'none'})")
    rate, rate_where = _record_rate(path.parent / "record.json")
    return PlanSource(str(path), envs[env_id], rate, rate_where)


def reanalysed(source: Any, spec: StudySpec, where: str) -> PlanSource:
    """The summary of a run source's threshold runs under this study's analysis settings."""
    from analysis import analyse
    from analysis.loader import load_runs
    from analysis.margins import env_facts
    from analysis.report import SPENDING
    from analysis.summary import analysis_summary

    th = spec.threshold
    assert th is not None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the report lists what the analysis warns about
        loaded = load_runs(source)
        runs = {k: v for k, v in loaded.runs.items() if k.env_id == spec.env_id}
        if not runs:
            found = sorted({k.env_id for k in loaded.runs})
            raise SpecError(f"--plan-from: {where} has no runs of {spec.env_id} (it has {', '.join(found)})")
        analysis = analyse(runs, {spec.env_id: env_facts(spec.env_id)}, th.margins, looks=th.seeds.looks,
                           kl_estimate=th.kl_estimate, max_seeds=th.seeds.max, spending=SPENDING)
    env = analysis_summary(analysis, source.name)["envs"][spec.env_id]
    return PlanSource(where, env, notes=["re-analysed with this study's margins, looks and seeds maximum"])


def plan_source(spec: StudySpec, plan_from: Path | None, tracking_uri: str | None,
                results: Path = RESULTS) -> PlanSource | None:
    """The figures of the power plan (module docstring); None when nothing has any for this study.
    Raises SpecError for a ``--plan-from`` that holds none."""
    if plan_from is not None:
        path = Path(plan_from)
        if path.is_file() and path.name == "summary.json":
            return _from_summary(path, spec.env_id)
        if (path / "manifest.json").is_file():
            from records.archive import ArchiveError, ArchiveRunSource

            try:
                found = reanalysed(ArchiveRunSource(path), spec, f"the archive {path}")
            except (ArchiveError, ValueError) as exc:
                if isinstance(exc, SpecError):
                    raise
                raise SpecError(f"--plan-from: the archive {path} cannot be analysed: {exc}") from None
            found.rate, found.rate_where = _record_rate(path.parent / "record.json")
            return found
        if (path / "summary.json").is_file():
            return _from_summary(path / "summary.json", spec.env_id)
        raise SpecError(f"--plan-from: {path} is not allowed: a folder or file with a summary.json "
                        "(results/hopper), or a study archive (results/hopper/archive)")
    own = _own_store(spec, tracking_uri)
    if own is not None:
        return own
    from study.results import ENVS

    for name, env_id in ENVS.items():
        path = results / name / "summary.json"
        if env_id == spec.env_id and path.is_file():
            found = _from_summary(path, spec.env_id)
            found.where = f"the committed study {_shown(path)}"
            return found
    return None


def _own_store(spec: StudySpec, tracking_uri: str | None) -> PlanSource | None:
    """The study's own threshold runs, from an existing sqlite store (a dry run creates no store)."""
    prefix = "sqlite:///"
    if not tracking_uri or not tracking_uri.startswith(prefix) or not Path(tracking_uri[len(prefix):]).is_file():
        return None
    from mlflow.tracking import MlflowClient

    from records.source import MlflowRunSource

    client = MlflowClient(tracking_uri)
    experiment = client.get_experiment_by_name(spec.name)
    if experiment is None:
        return None
    source = MlflowRunSource(client, experiment)
    try:
        return reanalysed(source, spec, f"this study's own runs in {tracking_uri}")
    except ValueError:  # no threshold runs yet (ReportError) or none usable
        return None


@dataclass
class PPlan:
    """What settling one p takes."""

    p: float
    have: int
    """Seeds the p has."""
    criteria: list[tuple[str, int | None, int | None]]
    """(metric criterion, design seeds per side, plug-in seeds per side) of its open criteria."""
    need: int | None
    """Seeds per side that settle every open criterion that seeds can settle (rounded up to the waves);
    None: none can (each needs more than the analysis' cap, analysis.model.SEEDS_CAP, or has no figure)."""
    cells: int
    """Cells of this p (the subsample arm and its controls)."""


def p_plans(env: Mapping[str, Any], spec: StudySpec) -> list[PPlan]:
    """Per p < 1 with an open criterion: its criteria's figures and the seeds that settle it."""
    th = spec.threshold
    assert th is not None
    out = []
    for key, metrics in sorted(env["verdicts"].items(), key=lambda kv: -float(kv[0])):
        p = float(key)
        criteria = []
        for metric, verdict in metrics.items():
            for name, c in verdict.get("criteria", {}).items():
                if c["verdict"] in OPEN_VERDICTS:
                    criteria.append((f"{metric} {name}", c.get("seeds_needed_design"), c.get("seeds_needed")))
        if not criteria:
            continue
        designs = [d for _, d, _ in criteria if d is not None]
        need = _on_waves(max(designs), spec) if designs else None
        have = int(env["seeds"].get(key, 0))
        out.append(PPlan(p, have, criteria, need, len(th.cells([p]))))
    return out


def _on_waves(n: int, spec: StudySpec) -> int:
    """n rounded up to the seeds the plan's waves reach (initial + k x step)."""
    seeds = spec.threshold.seeds  # type: ignore[union-attr]
    if not seeds.step or n <= seeds.initial:
        return max(n, seeds.initial)
    return seeds.initial + math.ceil((n - seeds.initial) / seeds.step) * seeds.step


def seed_runs(plans: list[PPlan], baseline: int) -> tuple[int, int]:
    """(seed runs that settle every p of ``plans`` that can be settled, the seeds p = 1 then has)."""
    runs, top = 0, baseline
    for pp in plans:
        if pp.need is None:
            continue
        runs += max(0, pp.need - pp.have) * pp.cells
        top = max(top, pp.need)
    return runs + (top - baseline), top


def _hours(steps: float, rate: float | None) -> str:
    return "" if not rate else f", {steps / rate / 3600:.2g} h here"


def plan_lines(spec: StudySpec, source: PlanSource, rate: float | None = None, rate_where: str = "") -> list[str]:
    """The power plan's lines (module docstring). ``rate``: the dry run's own estimate of the stage's env
    steps per second, used when the source has no measured rate."""
    from study.stages.threshold import trained_steps

    th = spec.threshold
    assert th is not None
    if source.rate:
        rate, rate_where = source.rate, source.rate_where
    per_seed = trained_steps(th.budget_steps, spec.rollout_steps())
    env = source.env
    baseline = int(env["seeds"].get("1", 0))
    spent = sum(int(n) * len(th.cells([float(p)])) for p, n in env["seeds"].items()) * per_seed
    lines = [f"power plan from {source.where}: seeds per side for 80% power to show equivalent if the true "
             "difference is 0 (the design figure; in brackets the plug-in one at the observed difference), "
             f"per open criterion; {steps_text(per_seed)} env steps per seed run",
             *(f"  ({n})" for n in source.notes)]
    if rate:
        lines.append(f"  rate: {rate_where}")
    plans = p_plans(env, spec)
    if not plans:
        lines.append("  no criterion is open at any p: nothing more to settle")
        return lines
    for pp in plans:
        ranked = sorted((c for c in pp.criteria if c[1] is not None), key=lambda c: -c[1])
        shown = ", ".join(f"{name} {d} ({g if g is not None else '>100'})" for name, d, g in ranked[:SHOWN])
        more = len(ranked) - SHOWN
        lines.append(f"  p = {pp.p:g} ({pp.have} seeds; {baseline} at p = 1): {shown or 'none settleable'}"
                     + (f" and {more} more" if more > 0 else ""))
        never = [name for name, d, _ in pp.criteria if d is None]
        if never:
            lines.append(f"    not settleable with 100 seeds per side: {', '.join(never)} (the dose-response "
                         "model or the settleability rule must answer these)")
        if pp.need is None:
            continue
        runs, _ = seed_runs([pp], baseline)
        steps = runs * per_seed
        if runs == 0:
            lines.append(f"    -> {pp.need} seeds per side: it has them (the figure is for a true difference 0)")
            continue
        beyond = f"; beyond the seeds max {th.seeds.max}" if pp.need > th.seeds.max else ""
        lines.append(f"    -> {pp.need} seeds per side: {runs} seed runs ({pp.cells} cell(s) at p = {pp.p:g}"
                     f"{', and p = 1' if pp.need > baseline else ''}), {steps_text(steps)} env steps"
                     f"{_hours(steps, rate)}{beyond}")
    budget = th.budget
    cap = None if budget is None else budget.env_steps
    if budget is not None and budget.hours is not None and rate:
        cap = min(cap if cap is not None else math.inf, budget.hours * 3600 * rate)
    paper = [pp for pp in plans if math.isclose(pp.p, PAPER_P) and pp.need is not None]
    if paper:
        runs, _ = seed_runs(paper, baseline)
        fits = "" if cap is None else (" (within the budget)" if spent + runs * per_seed <= cap
                                       else " (past the budget)")
        lines.append(f"  the paper's p = {PAPER_P:g} alone: {runs} seed runs, {steps_text(runs * per_seed)} env steps"
                     f"{_hours(runs * per_seed, rate)}{fits}")
    runs, top = seed_runs(plans, baseline)
    steps = runs * per_seed
    lines.append(f"  every settleable p: {runs} seed runs, {steps_text(steps)} env steps{_hours(steps, rate)} "
                 f"(p = 1 to {top} seeds); spent so far {steps_text(spent)}")
    needed = spent + steps
    if budget is None:
        lines.append(f"  no stage budget: the seeds max {th.seeds.max} alone limits it; a budget of "
                     f"{steps_text(needed)} env steps would cover the plan")
    else:
        if cap is None:
            lines.append(f"  the budget {budget.describe()} cannot be priced here (no rate)")
        elif needed <= cap:
            lines.append(f"  the budget {budget.describe()} covers it ({steps_text(needed)} with what is spent)")
        else:
            lines.append(f"  the budget {budget.describe()} does not cover it: {steps_text(needed)} env steps "
                         f"would{_hours(needed, rate).replace(', ', ' (') + ')' if rate else ''}")
    if any(pp.need is not None and pp.need > th.seeds.max for pp in plans):
        lines.append(f"  the seeds max {th.seeds.max} stops some p short of their figure: raise it "
                     "(threshold.seeds.max) for the plan to run")
    return lines
