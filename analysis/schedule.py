"""Where the next seed wave goes: the p that narrow the located threshold, and the p of the settle list.

Pure: from one environment's analysis so far (the pairwise verdicts of its criteria, their dose-response
fits, their settleability) and the plan (the p grid, seeds per p so far, the seed maximum, the settle
list), :func:`next_wave` returns the p that get seeds next, each with the reason(s) it was chosen:

- **walk edge**: the stop p of the model-free walk on the settleable criteria, when it is inconclusive or
  insufficient (every larger p is equivalent, so only it can move the walk);
- **model bound**: the model-based located threshold (:mod:`analysis.dose`) is the most restrictive
  criterion's tolerated drop; the next tested p below it is where the fixed sequence stopped. When that p
  is not shown different, its bound is what more seeds narrow: it and the tested p beside it with the
  fewer seeds (the bound's degrees of freedom are the fewer seeds of the two tested p nearest the dose),
  and the tested p on either side of the estimated crossing (they pin the shape there);
- **settle**: each p of the settle list (the paper's 0.75 by default) while one of its settleable
  criteria is undecided (inconclusive or insufficient) pairwise.

Criteria that are not settleable (:mod:`analysis.settle`) never pull seeds: they enter neither the walk
edge, nor the model bound, nor the settle list's check. A p already at the seed maximum gets none. The
baseline p = 1 is added (first) whenever any p gets seeds, since it enters every comparison and the
spending's information fraction. Nothing (an empty wave, with why) when the answer is settled on both
sides, the settle list is decided, or the seeds run out. The p are ordered by how many of the three
goals they serve, then walk edge, model bound, settle, so a budget that trims a wave (``max_ps``, or the
stage's own budget check) keeps the most useful.

docs/analysis.md ("Seed schedule") has the simulation that compares it with the walk-edge-only
schedule (:func:`analysis.walk.open_p`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from analysis.model import BASELINE_P, Verdict, combine
from analysis.settle import design_seeds, is_settleable
from records import names

OPEN_VERDICTS = (Verdict.INCONCLUSIVE, Verdict.INSUFFICIENT)
"""Pairwise verdicts more seeds can still change."""

GOALS = ("walk edge", "model bound", "settle")
"""The reasons a p gets seeds, in the order that breaks ties."""


@dataclass(frozen=True)
class CriterionState:
    """One criterion's state for the schedule: its pairwise verdict at each tested p < 1, whether the plan
    can settle it, and its dose-response fit (None: not fitted or not decidable)."""

    metric: str
    name: str
    settleable: bool
    verdicts: Mapping[float, Verdict]
    dose: object | None = None
    """An :class:`analysis.dose.DoseResult` (duck-typed: doses, verdicts, tolerated_drop, crossing,
    crossing_interval, decidable)."""

    @property
    def label(self) -> str:
        return f"{self.metric} {self.name}"


@dataclass(frozen=True)
class Plan:
    """What the schedule may spend: the p grid (1 included), seeds per p so far, the seed maximum per p,
    the settle list, and at most ``max_ps`` p below 1 per wave (None: no cap)."""

    p_grid: Sequence[float]
    seeds: Mapping[float, int]
    max_seeds: int
    settle: Sequence[float] = (0.75,)
    max_ps: int | None = None


@dataclass(frozen=True)
class Wave:
    """The next wave: the p that get seeds (baseline first, then by priority) and why, one reason line
    per p; ``why_none`` says why nothing gets seeds when ``ps`` is empty."""

    ps: tuple[float, ...]
    reasons: Mapping[float, str] = field(default_factory=dict)
    why_none: str = ""

    def lines(self) -> list[str]:
        """One line per p: "p = 0.75: settle 0.75: ..."."""
        if not self.ps:
            return [self.why_none]
        return [f"p = {p:g}: {self.reasons.get(p, '')}" for p in self.ps]

    def to_dict(self) -> dict:
        return {"ps": list(self.ps), "reasons": {f"{p:g}": self.reasons.get(p, "") for p in self.ps},
                "why_none": self.why_none or None}


def _fmt_d(d: float | None) -> str:
    return "-" if d is None or not math.isfinite(d) else f"{1.0 - d:.2f}"


def walk_stop(criteria: Sequence[CriterionState], p_values: Sequence[float]) -> tuple[float | None, Verdict | None]:
    """(stop p, its verdict) of the fixed-sequence walk down from 1 on the settleable criteria (each p's
    verdict the most serious of theirs); (None, None) when every tested p is equivalent or none is
    settleable."""
    kept = [c for c in criteria if c.settleable]
    if not kept:
        return None, None
    for p in sorted(p_values, reverse=True):
        found = [c.verdicts[p] for c in kept if p in c.verdicts]
        if not found:
            continue
        verdict = combine(found)
        if verdict is not Verdict.EQUIVALENT:
            return p, verdict
    return None, None


def _model_picks(criteria: Sequence[CriterionState], tested: Sequence[float],
                 seeds: Mapping[float, int]) -> dict[float, str]:
    """p -> reason of the model bound (see the module docstring); empty when the model-based answer is
    settled (the next tested p is shown different) or no settleable criterion has a fit."""
    fitted = [c for c in criteria if c.settleable and c.dose is not None and getattr(c.dose, "decidable", False)
              and c.dose.doses]
    if not fitted:
        return {}
    binding_d = min(c.dose.tolerated_drop for c in fitted)
    binding = [c for c in fitted if math.isclose(c.dose.tolerated_drop, binding_d, abs_tol=1e-9)]
    below = sorted(d for d in binding[0].dose.doses if d > binding_d + 1e-9)
    if not below:
        return {}  # tolerated down to the lowest tested p: located on its side
    d_next = below[0]
    open_at: list[CriterionState] = []
    for c in binding:
        verdict = dict(zip(c.dose.doses, c.dose.verdicts)).get(d_next)
        if verdict is not None and verdict is not Verdict.DIFFERENT and verdict is not Verdict.EQUIVALENT:
            open_at.append(c)
    if not open_at:
        return {}  # the next p is shown different: the model-based threshold is pinned between the two
    p_next = round(BASELINE_P - d_next, 12)
    names = ", ".join(c.label for c in open_at)
    picks: dict[float, str] = {p_next: f"model bound: next p to claim {p_next:g} ({names} not shown inside there)"}
    grid = sorted(p for p in tested if p < BASELINE_P)
    i = grid.index(p_next) if p_next in grid else -1
    if i >= 0:
        neighbours = [grid[j] for j in (i - 1, i + 1) if 0 <= j < len(grid)]
        if neighbours:
            q = min(neighbours, key=lambda p: (seeds.get(p, 0), abs(p - p_next)))
            if seeds.get(q, 0) <= seeds.get(p_next, 0):
                picks.setdefault(q, f"model bound: beside {p_next:g} (the bound's df there, {seeds.get(q, 0)} seeds)")
    for c in open_at:
        crossing = c.dose.crossing
        if crossing is None:
            continue
        p_cross = BASELINE_P - crossing
        lo, hi = c.dose.crossing_interval
        above = [p for p in grid if p >= p_cross - 1e-9]
        under = [p for p in grid if p < p_cross - 1e-9]
        near = ([min(above)] if above else []) + ([max(under)] if under else [])
        text = (f"model bound: estimated crossing {p_cross:.2f} [{_fmt_d(hi)}, {_fmt_d(lo)}] ({c.label}), "
                "nearest tested p " + " / ".join(f"{p:g}" for p in sorted(near)))
        for p in near:
            picks.setdefault(p, text)
    return picks


def next_wave(criteria: Sequence[CriterionState], plan: Plan) -> Wave:
    """The next wave for one environment (see the module docstring)."""
    tested = sorted({p for c in criteria for p in c.verdicts} | {p for p in plan.p_grid if p < BASELINE_P},
                    reverse=True)
    has_room = {p: plan.seeds.get(p, 0) < plan.max_seeds for p in tested}
    reasons: dict[float, list[tuple[int, str]]] = {}

    def add(p: float, goal: int, text: str) -> None:
        reasons.setdefault(p, []).append((goal, text))

    stop, verdict = walk_stop(criteria, tested)
    if stop is not None and verdict in OPEN_VERDICTS:
        undecided = [c.label for c in criteria if c.settleable and c.verdicts.get(stop) in OPEN_VERDICTS]
        add(stop, 0, f"walk edge ({verdict.value} at {stop:g}: {', '.join(undecided)})")
    for p, text in _model_picks(criteria, tested, plan.seeds).items():
        add(p, 1, text)
    for p in plan.settle:
        undecided = [c.label for c in criteria if c.settleable and c.verdicts.get(p) in OPEN_VERDICTS]
        if undecided:
            add(p, 2, f"settle {p:g}: {', '.join(undecided)} undecided (settleable)")
    if not reasons:
        if not any(c.settleable for c in criteria):
            return Wave((), {}, "no criterion is settleable with the plan's seeds: none pulls seeds (analysis/settle.py)")
        return Wave((), {}, "the answer is settled and the settle list decided: no p left open")
    full = sorted(p for p in reasons if not has_room.get(p, False))
    chosen = [p for p in reasons if has_room.get(p, False)]
    if not chosen or not plan.seeds.get(BASELINE_P, 0) < plan.max_seeds:
        return Wave((), {}, "no seeds left: " + ", ".join(f"{p:g}" for p in sorted(reasons, reverse=True))
                    + f" would need more than the plan's {plan.max_seeds} seeds"
                    + ("" if chosen else " (each is at it)") + ("" if plan.seeds.get(BASELINE_P, 0) < plan.max_seeds
                                                                  else "; the baseline is at it"))
    chosen.sort(key=lambda p: (-len({g for g, _ in reasons[p]}), min(g for g, _ in reasons[p]), -p))
    if plan.max_ps is not None:
        chosen = chosen[:plan.max_ps]
    text = {p: "; ".join(t for _, t in sorted(reasons[p])) for p in chosen}
    if full:
        text[BASELINE_P] = ("baseline (enters every comparison); at the seed maximum: "
                            + ", ".join(f"{p:g}" for p in full))
    else:
        text[BASELINE_P] = "baseline (enters every comparison)"
    return Wave((BASELINE_P, *chosen), text)


WAVE_TAG = names.TAG_SCHEDULE_WAVE
"""Prefix of the threshold stage run's tags that record each later wave's choice (``schedule.wave2``, ...)."""


def wave_tag(k: int, choices: Mapping[str, Wave]) -> tuple[str, str]:
    """(key, value) of the stage run's tag for wave ``k``'s (0-based) choice per environment, as JSON
    (MLflow's tag limit kept: reasons are shortened first); the threshold stage sets it."""
    import json

    body = {env_id: wave.to_dict() for env_id, wave in sorted(choices.items())}
    text = json.dumps(body, sort_keys=True)
    if len(text) > 5000:
        for entry in body.values():
            entry["reasons"] = {p: r[:120] for p, r in entry["reasons"].items()}
        text = json.dumps(body, sort_keys=True)[:5000]
    return f"{WAVE_TAG}{k + 1}", text


def wave_lines(tags: Mapping[str, str]) -> list[str]:
    """The report's "Waves" part from a stage run's tags: one bullet per later wave and p, in wave order
    (empty when the stage recorded none: a single wave, or a study from before the schedule)."""
    import json

    found = []
    for key, value in tags.items():
        if key.startswith(WAVE_TAG) and key[len(WAVE_TAG):].isdigit():
            found.append((int(key[len(WAVE_TAG):]), value))
    lines = []
    for number, value in sorted(found):
        try:
            body = json.loads(value)
        except ValueError:
            lines.append(f"- wave {number}: (record unreadable)")
            continue
        for env_id, entry in sorted(body.items()):
            where = f" ({env_id})" if len(body) > 1 else ""
            if not entry.get("ps"):
                lines.append(f"- wave {number}{where}: none added: {entry.get('why_none') or 'no p left open'}")
                continue
            for p in entry["ps"]:
                lines.append(f"- wave {number}{where}, p = {p:g}: {entry['reasons'].get(f'{p:g}', '')}")
    return lines


def planned_level(looks: int, alpha: float, spending: str = "obf") -> float:
    """The one-sided level of the plan's last look (``looks`` evenly spaced, full information): the level
    settleability is judged at for scheduling, since the plan settles at its end, not at the look now
    (O'Brien-Fleming's first looks are far stricter: at 5 of 20 seeds nearly nothing would count)."""
    from analysis.spending import nominal_levels

    return nominal_levels([(k + 1) / looks for k in range(looks)], alpha, spending)[-1]


def states(env, dose=None, settle_alpha: float | None = None) -> list[CriterionState]:  # type: ignore[no-untyped-def]
    """The schedule's view of one environment's analysis: ``env`` an :class:`analysis.model.EnvResult`,
    ``dose`` its :class:`analysis.dose.EnvDose` (None: no model bound). Not-decidable criteria are left
    out (no seeds settle them). Settleable: the design figure of :mod:`analysis.settle` from the p = 1
    seeds so far within the plan's maximum, at ``settle_alpha`` (:func:`planned_level`; None: as the
    analysis judged it, ``env.settle``, where a criterion without an entry is not settleable)."""
    fits = {}
    if dose is not None:
        for m, md in dose.per_metric.items():
            for r in md.criteria:
                fits[(m, r.criterion)] = r
    out: dict[tuple[str, str], dict[float, Verdict]] = {}
    for (p, metric), mv in env.verdicts.items():
        for c in mv.criteria:
            if c.verdict is Verdict.NOT_DECIDABLE:
                continue
            out.setdefault((metric, c.name), {})[p] = c.verdict
    settle = env.settle or {}

    def settleable(key: tuple[str, str]) -> bool:
        if settle_alpha is None or key not in env.criterion_values:
            return bool(settle.get(key, (env.max_seeds is None,))[0])
        spec, by_p = env.criterion_values[key]
        x1 = np.asarray(by_p.get(BASELINE_P, ()), dtype=float)
        return is_settleable(design_seeds(spec, x1, settle_alpha), env.max_seeds)

    return [CriterionState(m, name, settleable((m, name)), verdicts, fits.get((m, name)))
            for (m, name), verdicts in sorted(out.items())]


__all__ = ["GOALS", "OPEN_VERDICTS", "WAVE_TAG", "CriterionState", "Plan", "Wave", "next_wave", "planned_level",
           "states", "walk_stop", "wave_lines", "wave_tag"]
