"""Loading and validating a search-space file into a study spec, before Ray starts.

A search-space file is plain Python that defines one dict, ``STUDY``::

    STUDY = {
        "name": "hopper",                      # MLflow experiment and Tune run name
        "env_id": "Hopper-v5",
        "preset": "paper",                     # base settings: paper | tuned | None
        "base": {},                            # fixed overrides of the preset (config names)
        "cpus_per_trial": 1,
        "report_every_steps": 12_000,          # optional: env steps per Tune report (default: budget/50)
        "tune": {                              # optional stage: ASHA + Optuna
            "space": {"subsample_fraction": {"choice": [1.0, 0.75, 0.5]},
                      "update_epochs": {"int": [4, 10]}, "actor_lr": {"loguniform": [3e-5, 3e-4]}},
            "num_samples": 32, "budget_steps": 600_000, "seed": 0,
            "scheduler": {"type": "asha", "grace_steps": 100_000, "reduction_factor": 3},
            "search": {"type": "optuna", "seed": 0},
        },
        "threshold": {"budget_steps": 1_200_000,
                      "p_grid": [1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5],   # the default
                      "seeds": [0, 1, 2, 3, 4]},                               # the default
    }

Domains: ``choice`` (list), ``uniform`` / ``loguniform`` ([low, high]), ``int`` ([low, high], inclusive).
Every key is checked against the config names; a misspelling names the closest valid key.
"""

from __future__ import annotations

import dataclasses
import runpy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainables.ppo.config import ConfigError, PPOConfig, closest_hint, config_keys
from trainables.tune_trainable import resolve_config

DOMAINS: tuple[str, ...] = ("choice", "uniform", "loguniform", "int")
SCHEDULERS: tuple[str, ...] = ("asha", "none")
SEARCHERS: tuple[str, ...] = ("optuna", "random")
THRESHOLD_GRID_MIN: tuple[float, ...] = (1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5)
"""The p values every threshold stage should cover (a warning names any that are missing); the default grid."""
DEFAULT_SEEDS: tuple[int, ...] = (0, 1, 2, 3, 4)
"""Seeds of every p in a threshold stage unless the file names others."""
REPORTS_PER_TRIAL = 50
"""Tune reports per trial when the file sets no ``report_every_steps``: a report every 2% of the budget
(whole PPO updates, so a budget under 50 rollouts reports every update). Enough for ASHA rungs and
progress; few enough that Tune's round trip per report is a small cost (see tune_trainable)."""


def default_report_steps(budget_steps: int) -> int:
    """Env steps per Tune report of a trial with this budget when the file sets no report_every_steps."""
    return budget_steps // REPORTS_PER_TRIAL


class SpecError(ValueError):
    """A search-space file that cannot run; the message names the file, the key and what is allowed."""


@dataclass(frozen=True)
class Domain:
    """One swept config key: ``kind`` in DOMAINS and its ``values`` (choices, or [low, high])."""

    kind: str
    """choice, uniform, loguniform or int."""
    values: tuple[Any, ...]
    """The choices, or (low, high)."""


@dataclass(frozen=True)
class TuneStageSpec:
    """The tune stage: ASHA (time attribute env_steps, metric eval_return) with a seeded searcher."""

    space: dict[str, Domain]
    """Swept keys and their domains."""
    num_samples: int
    """Trials the searcher proposes."""
    budget_steps: int
    """Env steps of a trial that ASHA never stops."""
    seed: int = 0
    """Seed of every tune trial's PPO run."""
    scheduler: str = "asha"
    """asha or none."""
    grace_steps: int = 0
    """ASHA grace period in env steps (0: a tenth of the budget)."""
    reduction_factor: float = 3.0
    """ASHA reduction factor."""
    search: str = "optuna"
    """optuna (seeded TPE) or random."""
    search_seed: int = 0
    """Seed of the searcher."""

    @property
    def grace(self) -> int:
        """The grace period actually used, in env steps."""
        return self.grace_steps or max(1, self.budget_steps // 10)


@dataclass(frozen=True)
class ThresholdStageSpec:
    """The threshold stage: every p of the grid times every seed, full budget, no early stopping."""

    p_grid: tuple[float, ...]
    """Fractions p to run; must include 1.0, the baseline."""
    seeds: tuple[int, ...]
    """Seeds of every p."""
    budget_steps: int
    """Env steps of every run."""

    @property
    def num_trials(self) -> int:
        return len(self.p_grid) * len(self.seeds)


@dataclass(frozen=True)
class StudySpec:
    """A validated study."""

    name: str
    """Experiment name (MLflow) and Tune run name."""
    env_id: str
    """Gymnasium environment id."""
    path: Path
    """The search-space file."""
    preset: str | None = "paper"
    """Base settings family (paper, tuned) or None."""
    base: dict[str, Any] = field(default_factory=dict)
    """Fixed overrides of the preset."""
    cpus_per_trial: int = 1
    """CPUs each trial holds (and torch threads it uses)."""
    tune: TuneStageSpec | None = None
    """The tune stage, if the file has one."""
    threshold: ThresholdStageSpec | None = None
    """The threshold stage."""
    report_every_steps: int | None = None
    """Env steps per Tune report, rounded up to whole updates by the trainable (None: a stage's
    budget / REPORTS_PER_TRIAL; 0: every update)."""
    warnings: tuple[str, ...] = ()
    """Things worth knowing that do not stop the study."""

    def base_params(self) -> dict[str, Any]:
        """Trial params shared by every trial of the study (before stage-specific keys)."""
        return {"env_id": self.env_id, "preset": self.preset, **self.base}

    def report_steps(self, budget_steps: int) -> int:
        """The trainable's ``report_every_steps`` in a stage whose trials run ``budget_steps``."""
        if self.report_every_steps is not None:
            return self.report_every_steps
        return default_report_steps(budget_steps)

    @property
    def stages(self) -> tuple[str, ...]:
        return tuple(s for s, v in (("tune", self.tune), ("threshold", self.threshold)) if v is not None)

    def rollout_steps(self) -> int:
        return resolve_config(self.base_params()).rollout_steps


def _closest(key: str, valid: tuple[str, ...] | list[str]) -> str:
    return closest_hint(key, valid, fallback="allowed")


class _Reader:
    """Reads one section of the file, naming the file and the section in every error."""

    def __init__(self, path: Path, section: str, data: Any, allowed: tuple[str, ...]) -> None:
        self.path, self.section = path, section
        if not isinstance(data, dict):
            self.fail(f"must be a dict, got {type(data).__name__}")
        for key in data:
            if key not in allowed:
                self.fail(f"unknown key '{key}'{_closest(key, allowed)}")
        self.data = data

    def fail(self, message: str) -> None:
        where = f"{self.section}: " if self.section else ""
        raise SpecError(f"{self.path}: {where}{message}")

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = ..., check=None, rule: str = "") -> Any:
        if key not in self.data:
            if default is ...:
                self.fail(f"missing required key '{key}'")
            return default
        value = self.data[key]
        ok = isinstance(value, kind) and not (isinstance(value, bool) and kind in (int, (int, float)))
        if not ok or (check is not None and not check(value)):
            self.fail(f"{key}={value!r} is not allowed{': ' + rule if rule else ''}")
        return value


def _domain(path: Path, key: str, raw: Any) -> Domain:
    section = f"tune.space.{key}"
    if not isinstance(raw, dict) or len(raw) != 1:
        raise SpecError(f"{path}: {section}: must be one of {{'choice': [...]}}, {{'uniform': [lo, hi]}}, "
                        f"{{'loguniform': [lo, hi]}}, {{'int': [lo, hi]}}; got {raw!r}")
    kind, values = next(iter(raw.items()))
    if kind not in DOMAINS:
        raise SpecError(f"{path}: {section}: unknown domain '{kind}'{_closest(kind, DOMAINS)}")
    if not isinstance(values, (list, tuple)) or not values:
        raise SpecError(f"{path}: {section}: {kind} needs a non-empty list, got {values!r}")
    if kind != "choice":
        if len(values) != 2 or not all(isinstance(v, (int, float)) for v in values) or values[0] >= values[1]:
            raise SpecError(f"{path}: {section}: {kind} needs [low, high] with low < high, got {values!r}")
        if kind == "loguniform" and values[0] <= 0:
            raise SpecError(f"{path}: {section}: loguniform needs low > 0, got {values!r}")
        if kind == "int" and not all(isinstance(v, int) for v in values):
            raise SpecError(f"{path}: {section}: int needs integer bounds, got {values!r}")
    return Domain(kind, tuple(values))


def _check_params(path: Path, where: str, params: dict[str, Any]) -> PPOConfig:
    """The resolved config of ``params``, or a SpecError saying where in the file it fails."""
    try:
        return resolve_config(params)
    except (ConfigError, ValueError) as exc:
        raise SpecError(f"{path}: {where}: {exc}") from None


def load_study(path: str | Path) -> StudySpec:
    """Run the file, read ``STUDY`` and validate every part of it; raises SpecError."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"{path}: no such search-space file")
    try:
        namespace = runpy.run_path(str(path))
    except Exception as exc:  # the file is user code: report its error, not ours
        raise SpecError(f"{path}: the file raised {type(exc).__name__}: {exc}") from None
    if "STUDY" not in namespace:
        raise SpecError(f"{path}: defines no STUDY dict (see study/spec.py for the format)")
    return parse_study(namespace["STUDY"], path)


def parse_study(data: Any, path: Path) -> StudySpec:
    """Validate a STUDY dict (see the module docstring)."""
    top = _Reader(path, "", data, ("name", "env_id", "preset", "base", "cpus_per_trial", "tune",
                                   "threshold", "report_every_steps"))
    name = top.get("name", str, check=lambda v: v.replace("-", "").replace("_", "").isalnum(),
                   rule="letters, digits, - and _ only")
    env_id = top.get("env_id", str)
    preset = top.get("preset", (str, type(None)), "paper")
    base = top.get("base", dict, {})
    cpus = top.get("cpus_per_trial", int, 1, check=lambda v: v >= 1, rule="an integer >= 1")
    report_every = top.get("report_every_steps", int, None, check=lambda v: v >= 0,
                           rule="an integer >= 0 (env steps per Tune report; 0: every update)")
    for key in ("env_id", "seed", "total_steps"):
        if key in base:
            top.fail(f"base: '{key}' is set by the study itself (env_id, the stage's seeds and budget)")
    spec_warnings: list[str] = []
    common = {"env_id": env_id, "preset": preset, **base}
    # Unknown keys in base fail here, naming the closest config key.
    rollout = _check_params(path, "base", common).rollout_steps

    tune_spec = None
    if "tune" in data:
        t = _Reader(path, "tune", data["tune"], ("space", "num_samples", "budget_steps", "seed",
                                                  "scheduler", "search"))
        space_raw = t.get("space", dict)
        if not space_raw:
            t.fail("space is empty; name at least one config key to sweep")
        space = {}
        for key, raw in space_raw.items():
            if key not in config_keys():
                t.fail(f"space: unknown config key '{key}'{_closest(key, config_keys())}")
            if key in ("env_id", "seed", "total_steps"):
                t.fail(f"space: '{key}' cannot be swept")
            space[key] = _domain(path, key, raw)
        budget = t.get("budget_steps", int, check=lambda v: v >= rollout,
                       rule=f"at least one rollout ({rollout} env steps)")
        sched = _Reader(path, "tune.scheduler", t.data.get("scheduler", {}),
                        ("type", "grace_steps", "reduction_factor"))
        search = _Reader(path, "tune.search", t.data.get("search", {}), ("type", "seed"))
        tune_spec = TuneStageSpec(
            space=space,
            num_samples=t.get("num_samples", int, check=lambda v: v >= 1, rule="an integer >= 1"),
            budget_steps=budget,
            seed=t.get("seed", int, 0),
            scheduler=sched.get("type", str, "asha", check=lambda v: v in SCHEDULERS,
                                rule=f"one of {', '.join(SCHEDULERS)}"),
            grace_steps=sched.get("grace_steps", int, 0, check=lambda v: 0 <= v <= budget,
                                  rule=f"between 0 and budget_steps={budget}"),
            reduction_factor=float(sched.get("reduction_factor", (int, float), 3.0, check=lambda v: v > 1,
                                             rule="a number > 1")),
            search=search.get("type", str, "optuna", check=lambda v: v in SEARCHERS,
                              rule=f"one of {', '.join(SEARCHERS)}"),
            search_seed=search.get("seed", int, 0),
        )
        # Every choice and both ends of every range (a range's values are its ends) must make a valid
        # config on their own.
        for key, dom in space.items():
            for value in dom.values:
                value = int(value) if dom.kind == "int" else value
                _check_params(path, f"tune.space.{key}={value!r}", {**common, key: value})

    threshold_spec = None
    if "threshold" in data:
        th = _Reader(path, "threshold", data["threshold"], ("p_grid", "seeds", "budget_steps"))
        grid = th.get("p_grid", (list, tuple), list(THRESHOLD_GRID_MIN), check=lambda v: len(v) > 0,
                      rule="a non-empty list of p")
        for p in grid:
            if not isinstance(p, (int, float)) or not 0 < p <= 1:
                th.fail(f"p_grid: {p!r} is not a fraction in (0, 1]")
        if len(set(grid)) != len(grid):
            th.fail(f"p_grid has duplicates: {list(grid)}")
        grid = tuple(float(p) for p in grid)
        if 1.0 not in grid:
            th.fail("p_grid must include 1.0: the vanilla baseline every p is compared with")
        seeds = th.get("seeds", (list, tuple), list(DEFAULT_SEEDS), check=lambda v: len(v) > 0 and all(
            isinstance(s, int) and not isinstance(s, bool) for s in v) and len(set(v)) == len(v),
            rule="a non-empty list of distinct integers")
        budget = th.get("budget_steps", int, check=lambda v: v >= rollout,
                        rule=f"at least one rollout ({rollout} env steps)")
        for p in grid:
            _check_params(path, f"threshold.p_grid={p}", {**common, "subsample_fraction": p})
        missing = [p for p in THRESHOLD_GRID_MIN if p not in grid]
        if missing:
            spec_warnings.append(f"threshold.p_grid lacks {missing} of the recommended grid {list(THRESHOLD_GRID_MIN)}")
        if len(seeds) < 2:
            spec_warnings.append("threshold.seeds has one seed: confidence intervals need at least 2")
        threshold_spec = ThresholdStageSpec(grid, tuple(seeds), budget)
    if tune_spec is None and threshold_spec is None:
        top.fail("has neither a 'tune' nor a 'threshold' stage")
    return StudySpec(name=name, env_id=env_id, path=path, preset=preset, base=dict(base),
                     cpus_per_trial=cpus, tune=tune_spec, threshold=threshold_spec,
                     report_every_steps=report_every, warnings=tuple(spec_warnings))


def smoke_variant(spec: StudySpec) -> StudySpec:
    """The local two-core test mode: same code path, tiny budgets, a few trials of both stages.

    Tune: 4 trials of at most 3 rollouts, ASHA grace one rollout and reduction factor 2. Threshold:
    p in {1.0, 0.75}, 2 seeds, 2 rollouts. One evaluation episode; evaluation and a Tune report after
    every update.
    """
    rollout = spec.rollout_steps()
    base = {**spec.base, "eval_episodes": 1, "eval_interval": rollout}
    tune_spec = spec.tune
    if tune_spec is None:
        tune_spec = TuneStageSpec(space={"subsample_fraction": Domain("choice", (1.0, 0.75))},
                                  num_samples=4, budget_steps=3 * rollout)
    tune_spec = dataclasses.replace(tune_spec, num_samples=min(4, tune_spec.num_samples),
                                    budget_steps=3 * rollout, grace_steps=rollout, reduction_factor=2.0)
    grid = (1.0, 0.75)
    threshold_spec = ThresholdStageSpec(grid, (0, 1), 2 * rollout)
    return dataclasses.replace(spec, name=f"{spec.name}-smoke", base=base, tune=tune_spec,
                               threshold=threshold_spec, cpus_per_trial=1, report_every_steps=None)


def steps_text(steps: float) -> str:
    """1_200_000 -> '1.2M', 600_000 -> '600k'."""
    if steps >= 1e6:
        return f"{steps / 1e6:.3g}M"
    if steps >= 1e3:
        return f"{steps / 1e3:.3g}k"
    return f"{int(steps)}"

