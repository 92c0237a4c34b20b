"""Loading and validating a search-space file into a study spec, before Ray starts.

A search-space file is plain Python that defines one dict, ``STUDY``; it says only what differs from the
preset and the defaults below. Every key::

    STUDY = {
        "name": "hopper",                      # MLflow experiment and Tune run name (required)
        "env_id": "Hopper-v5",                 # gymnasium id (required)
        "preset": "paper",                     # base settings: paper (default) | tuned | None
        "base": {},                            # fixed overrides of the preset (config names)
        "env_kwargs": {"max_episode_steps": 500},  # gymnasium.make keyword arguments (default {})
        "env_module": "my_envs.py",            # registers env_id when imported: a .py path (relative to
                                               # this file) or a module name on PYTHONPATH (default None)
        "return_range": [0, 1000],             # lowest and highest episode return (default: inferred
                                               # where it can be, docs/analysis.md "Ceilings"; else None)
        "cpus_per_trial": 1,                   # CPUs (and threads) each trial holds
        "seeds_per_trial": 5,                  # seeds a trial trains together (default DEFAULT_SEEDS_PER_TRIAL)
        "max_failures": 2,                     # retries of a trial whose process dies (default 2)
        "max_concurrent": 0,                   # trials at once (0: as many as the CPUs allow)
        "report_every_steps": 12_000,          # env steps per Tune report (default: a stage's budget / 50)
        "tune": {                              # optional stage: ASHA + Optuna
            "space": {"update_epochs": {"choice": [4, 6, 8, 10]},
                      "actor_lr": {"loguniform": [3e-5, 3e-4]}},  # p: the default grid unless named
            "num_samples": 32,
            "budget_steps": 600_000,           # default: half the threshold budget
            "seed": 0,                         # first seed of every tune trial (default 0)
            "scheduler": {"type": "asha", "grace_steps": 75_000, "reduction_factor": 3},  # grace: budget/8
            "search": {"type": "optuna", "seed": 0},
        },
        "threshold": {                         # optional stage (default: the whole default below)
            "budget_steps": 1_200_000,         # default: the preset's budget (total_steps)
            "p_grid": [1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5],     # the default
            "seeds": {"initial": 5, "step": 5, "max": 20},              # the default; or a list [0, 1, 2]
            "settings": "baseline",            # baseline (default) | paper_table | per_p
            "arms": ["subsample", "steps_matched"],  # default ["subsample"]; controls (steps_matched, resampled)
            "arm_p_grid": [0.75, 0.5],         # the p < 1 of p_grid where the controls run (default: every one)
            "margins": {"eval_return": 0.1},   # overrides of the declared margins (analysis.margins)
            "kl_estimate": "kl_after",         # the KL the kl criteria judge: kl_after (default) | kl
            "budget": {"env_steps": 1.2e8},    # cap on the whole stage (default: none): env_steps and/or
                                               # hours (at the stage's measured rate); no wave starts that
                                               # would pass it
            "settle": [0.75],                  # p < 1 whose settleable criteria get seeds until decided
        },
    }

Domains: ``choice`` (list), ``uniform`` / ``loguniform`` ([low, high]), ``int`` ([low, high], inclusive).
Every key is checked against the config names; a misspelling names the closest valid key. Command-line
overrides (``--budget-steps``, ``--threshold-budget`` and friends) are applied to this dict before it is checked, so they get the
same checks and messages, naming the option instead of the file.

Threshold settings: ``baseline``: every p runs the p = 1 baseline's settings (the preset's p = 1 column,
and the tune stage's best at p = 1 when there is one), so only p changes; ``paper_table``: the preset's
column for each p (for MuJoCo the paper's table changes epochs, d_model and clip with p: a confound);
``per_p``: each p with the tune stage's best settings for that p.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import runpy
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from analysis.margins import MarginError, Margins
from analysis.model import DEFAULT_KL_ESTIMATE, KL_ESTIMATES
from trainables.ppo.config import ConfigError, PPOConfig, check_fraction, closest_hint, config_keys
from trainables.trial_config import resolve_config

DOMAINS: tuple[str, ...] = ("choice", "uniform", "loguniform", "int")
SCHEDULERS: tuple[str, ...] = ("asha", "none")
SEARCHERS: tuple[str, ...] = ("optuna", "random")
THRESHOLD_SETTINGS: tuple[str, ...] = ("baseline", "paper_table", "per_p")
THRESHOLD_ARMS: tuple[str, ...] = ("subsample", "steps_matched", "resampled")
"""The threshold stage's arms: ``subsample`` (Method 3, the compared arm; p = 1 is vanilla), the
``steps_matched`` control (every transition, Method 3's number of optimizer steps at the same p) and the
``resampled`` control (Method 3's minibatches, drawn afresh from all transitions every epoch)."""
DEFAULT_P_GRID: tuple[float, ...] = (1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5)
"""The p values every threshold stage should cover (a warning names any that are missing), the default
grid, and the default p choice of a tune space that names none."""
DEFAULT_SETTLE: tuple[float, ...] = (0.75,)
"""threshold.settle's default: the paper's claim (kept only when p_grid has it)."""
DEFAULT_SEEDS = {"initial": 5, "step": 5, "max": 20}
"""The threshold stage's default seeds plan: 5 seeds per p, then 5 more for the p values whose verdict is
still open, up to 20."""
DEFAULT_SEEDS_PER_TRIAL = 5
"""Seeds a trial trains together unless the file says otherwise. benchmarks/throughput.py: the
seed-batched learner's summed rate over the raw env rate at S = 1 / 5 / 10 is 0.66 / 0.76 / 0.77 on
Hopper-v5 and 0.17 / 0.44 / 0.59 on CartPole-v1, so on MuJoCo the gain has levelled off by 5; and 5 is
the threshold stage's seed wave, so a wave is one trial per p."""
DEFAULT_MAX_FAILURES = 2
"""Retries of a trial whose process dies, from its last checkpoint."""
REPORTS_PER_TRIAL = 50
"""Tune reports per trial when the file sets no ``report_every_steps``: a report every 2% of the budget
(whole PPO updates, so a budget under 50 rollouts reports every update). Enough for ASHA rungs and
progress; few enough that Tune's round trip per report is a small cost (see tune_trainable)."""
GRACE_FRACTION = 8
"""ASHA's default grace period is the tune budget divided by this."""
SET_BY_STUDY: tuple[str, ...] = ("env_id", "seed", "total_steps", "subsample_fraction")
"""Config names the study sets itself (env_id, the stage's seeds, budget and p): not allowed in ``base``."""


def default_report_steps(budget_steps: int) -> int:
    """Env steps per Tune report of a trial with this budget when the file sets no report_every_steps."""
    return budget_steps // REPORTS_PER_TRIAL


class SpecError(ValueError):
    """A search-space file that cannot run; the message names the file (or option), the key and what is
    allowed."""


@dataclass(frozen=True)
class Domain:
    """One swept config key: ``kind`` in DOMAINS and its ``values`` (choices, or [low, high])."""

    kind: str
    """choice, uniform, loguniform or int."""
    values: tuple[Any, ...]
    """The choices, or (low, high)."""

    @property
    def size(self) -> float:
        """Number of distinct values (inf for a continuous range)."""
        if self.kind == "choice":
            return float(len(self.values))
        if self.kind == "int":
            return float(self.values[1] - self.values[0] + 1)
        return math.inf


@dataclass(frozen=True)
class TuneStageSpec:
    """The tune stage: ASHA (time attribute env_steps, metric: the seed-mean eval_return) with a seeded
    searcher."""

    space: dict[str, Domain]
    """Swept keys and their domains."""
    num_samples: int
    """Trials the searcher proposes."""
    budget_steps: int
    """Env steps of a trial that ASHA never stops."""
    seed: int = 0
    """First seed of every tune trial (a trial of S seeds trains seed .. seed + S - 1)."""
    scheduler: str = "asha"
    """asha or none."""
    grace_steps: int = 0
    """ASHA grace period in env steps (0: the budget / GRACE_FRACTION)."""
    reduction_factor: float = 3.0
    """ASHA reduction factor."""
    search: str = "optuna"
    """optuna (seeded TPE) or random."""
    search_seed: int = 0
    """Seed of the searcher."""

    @property
    def grace(self) -> int:
        """The grace period actually used, in env steps."""
        return self.grace_steps or max(1, self.budget_steps // GRACE_FRACTION)

    @property
    def space_size(self) -> float:
        """Distinct configurations in the space (inf when a range is continuous)."""
        return math.prod(d.size for d in self.space.values())


@dataclass(frozen=True)
class SeedPlan:
    """The threshold stage's seeds: a fixed list, or waves (``initial`` seeds per p, then ``step`` more for
    the p values whose verdict is still open, up to ``max``)."""

    initial: int
    """Seeds per p of the first wave (all of them for a fixed list)."""
    step: int = 0
    """Seeds added per later wave (0: no later waves)."""
    max: int = 0
    """Most seeds per p (= initial for a fixed list)."""
    fixed: tuple[int, ...] = ()
    """The seeds of a fixed list (empty: seeds 0, 1, 2, ... in wave order)."""

    @property
    def looks(self) -> int:
        """Planned analyses: 1 for a fixed list, 1 + ceil((max - initial) / step) for waves."""
        if not self.step or self.max <= self.initial:
            return 1
        return 1 + math.ceil((self.max - self.initial) / self.step)

    def wave(self, k: int) -> tuple[int, ...]:
        """The seeds wave ``k`` (0-based) adds to each open p."""
        if self.fixed:
            return self.fixed if k == 0 else ()
        if k == 0:
            return tuple(range(self.initial))
        start = self.initial + (k - 1) * self.step
        return tuple(range(start, min(self.max, start + self.step)))

    def describe(self) -> str:
        if self.fixed:
            return f"seeds {list(self.fixed)}"
        if self.looks == 1:
            return f"{self.initial} seeds"
        return f"{self.initial} seeds, then +{self.step} per wave for open p up to {self.max} ({self.looks} looks)"


@dataclass(frozen=True)
class StageBudget:
    """A cap on the whole threshold stage: the stage adds no wave whose price would pass it
    (``study.stages.threshold.budget_stop``). Not part of the stage's plan fingerprint: it decides only
    whether another wave starts, never what a trial runs, so a ``--resume`` may raise or lower it."""

    env_steps: float | None = None
    """Env steps of every seed run of the stage, control arms included (None: no cap in env steps)."""
    hours: float | None = None
    """Wall-clock hours of the stage's waves, converted to env steps at the rate its waves so far ran
    at (None: no cap in hours)."""

    def describe(self) -> str:
        parts = ([f"{steps_text(self.env_steps)} env steps"] if self.env_steps is not None else []) + (
            [f"{self.hours:g} h"] if self.hours is not None else [])
        return " and ".join(parts)


@dataclass(frozen=True)
class ThresholdStageSpec:
    """The threshold stage: every p of the grid times every seed, full budget, no early stopping."""

    p_grid: tuple[float, ...]
    """Fractions p to run; includes 1.0, the baseline."""
    seeds: SeedPlan
    """Seeds per p."""
    budget_steps: int
    """Env steps of every run."""
    settings: str = "baseline"
    """baseline, paper_table or per_p (module docstring)."""
    margins: Margins = field(default_factory=Margins)
    """The declared margins (``analysis.margins`` defaults, with the file's overrides)."""
    arms: tuple[str, ...] = ("subsample",)
    """``subsample`` and optionally ``steps_matched`` and ``resampled`` (run beside it at arm_p_grid)."""
    kl_estimate: str = DEFAULT_KL_ESTIMATE
    """The logged KL the kl criteria judge (analysis.model.KL_ESTIMATES)."""
    arm_p_grid: tuple[float, ...] | None = None
    """The p < 1 where the controls run; None: every p < 1 of p_grid."""
    budget: StageBudget | None = None
    """The cap on the whole stage (None: only the seeds plan's ``max`` limits it)."""
    settle: tuple[float, ...] = (0.75,)
    """The p < 1 whose settleable criteria get seeds in later waves until each is decided (analysis.schedule);
    default the paper's 0.75 (left out when the grid lacks it)."""

    @property
    def control_ps(self) -> tuple[float, ...]:
        """The p values the control arms run at (empty without a control arm)."""
        if self.arms == ("subsample",):
            return ()
        return tuple(p for p in self.p_grid if p < 1.0 and (self.arm_p_grid is None or p in self.arm_p_grid))

    def cells(self, ps: tuple[float, ...] | list[float]) -> list[dict[str, Any]]:
        """The grid cells (config names) of these p values: every p, and the controls at those of them
        in control_ps."""
        out: list[dict[str, Any]] = [{"subsample_fraction": p} for p in ps]
        for arm in ("steps_matched", "resampled"):
            if arm in self.arms:
                out += [{"subsample_fraction": p, "method": arm} for p in ps if p in self.control_ps]
        return out

    @property
    def num_trials(self) -> int:
        """Seed runs of the first wave (all of them for a fixed list)."""
        return len(self.cells(self.p_grid)) * len(self.seeds.wave(0))

    @property
    def max_seed_runs(self) -> int:
        """Seed runs if every wave runs for every p."""
        return len(self.cells(self.p_grid)) * (len(self.seeds.fixed) or max(self.seeds.max, self.seeds.initial))


@dataclass(frozen=True)
class StudySpec:
    """A validated study."""

    name: str
    """Experiment name (MLflow) and the study's folder in the Tune storage."""
    env_id: str
    """Gymnasium environment id."""
    path: Path
    """The search-space file."""
    preset: str | None = "paper"
    """Base settings family (paper, tuned) or None."""
    base: dict[str, Any] = field(default_factory=dict)
    """Fixed overrides of the preset."""
    cpus_per_trial: int = 1
    """CPUs each trial holds (and threads it uses)."""
    seeds_per_trial: int = DEFAULT_SEEDS_PER_TRIAL
    """Seeds a trial trains together."""
    max_failures: int = DEFAULT_MAX_FAILURES
    """Retries of a trial whose process dies."""
    max_concurrent: int = 0
    """Trials at once (0: as many as the CPUs allow)."""
    tune: TuneStageSpec | None = None
    """The tune stage, if the file has one."""
    threshold: ThresholdStageSpec | None = None
    """The threshold stage, if the file has one."""
    report_every_steps: int | None = None
    """Env steps per Tune report, rounded up to whole updates by the trainable (None: a stage's
    budget / REPORTS_PER_TRIAL; 0: every update)."""
    warnings: tuple[str, ...] = ()
    """Things worth knowing that do not stop the study."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of ``gymnasium.make`` (``max_episode_steps`` included)."""
    env_module: str | None = None
    """The module that registers ``env_id``: a dotted name, or an absolute ``.py`` path (trainables.envs)."""
    return_range: tuple[float, float] | None = None
    """The declared (lowest, highest) episode return: the analysis' ceiling guard (None: inferred where
    ``trainables.envs.return_cap`` can, else guarded only when the seeds show a cap)."""

    def base_params(self) -> dict[str, Any]:
        """Trial params shared by every trial of the study (before stage-specific keys); env_kwargs and
        env_module only when set, so that a study without them keeps its plan's fingerprint."""
        env = {k: v for k, v in (("env_kwargs", self.env_kwargs), ("env_module", self.env_module)) if v}
        return {"env_id": self.env_id, "preset": self.preset, **env, **self.base}

    def env_factory(self) -> Any:
        """The learners' env_factory (None without env_kwargs and env_module)."""
        if not self.env_kwargs and not self.env_module:
            return None
        from trainables.envs import env_factory

        return env_factory(self.env_kwargs, self.env_module)

    def base_config(self) -> PPOConfig:
        """The resolved config of the study's base at p = 1, seed 0."""
        return resolve_config(self.base_params())

    def report_steps(self, budget_steps: int) -> int:
        """The trainable's ``report_every_steps`` in a stage whose trials run ``budget_steps``."""
        if self.report_every_steps is not None:
            return self.report_every_steps
        return default_report_steps(budget_steps)

    @property
    def stages(self) -> tuple[str, ...]:
        return tuple(s for s, v in (("tune", self.tune), ("threshold", self.threshold)) if v is not None)

    def rollout_steps(self) -> int:
        return self.base_config().rollout_steps


# -- command-line overrides -------------------------------------------------------------------------------

OVERRIDES: dict[str, tuple[str, ...]] = {
    "name": ("name",),
    "max_concurrent": ("max_concurrent",),
    "seeds_per_trial": ("seeds_per_trial",),
    "num_samples": ("tune", "num_samples"),
    "p_grid": ("threshold", "p_grid"),
    "seeds": ("threshold", "seeds"),
    "threshold_budget": ("threshold", "budget"),
}
"""Command-line option (``--num-samples`` etc.) -> where it goes in the STUDY dict. ``budget_steps`` goes
to every stage the run includes."""


def apply_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any],
                    stages: tuple[str, ...] | None = None) -> tuple[dict[str, Any], dict[str, str]]:
    """A copy of a STUDY dict with command-line values put in place, and where each came from.

    Returns (the new dict, {"<section>.<key>": "--option"}) so that a value the checks refuse is reported
    against the option, not the file. ``stages``: the stages this run includes (for ``budget_steps``).
    An option for a stage the file does not have (``--num-samples`` without a tune stage, ``--p-grid`` or
    ``--seeds`` without a threshold stage) is a SpecError naming the option: it must not add the stage
    nor blame the file for its missing keys.
    """
    out = copy.deepcopy(dict(data)) if isinstance(data, Mapping) else data
    sources: dict[str, str] = {}
    if not isinstance(out, dict):
        return out, sources
    for option, value in overrides.items():
        if value is None:
            continue
        flag = "--" + option.replace("_", "-")
        if option == "threshold_budget" and isinstance(value, str):
            value = parse_budget_option(value)
        if option == "budget_steps":
            targets = [(stage, "budget_steps") for stage in ("tune", "threshold")
                       if stage in out and (stages is None or stage in stages)]
        else:
            targets = [OVERRIDES[option]]
        for path in targets:
            if len(path) > 1 and path[0] not in out:
                raise SpecError(f"{flag}: the study has no {path[0]} stage (it sets {'.'.join(path)})")
            where = out
            for part in path[:-1]:
                where = where[part]
                if not isinstance(where, dict):
                    break  # parse_study reports the section that is not a dict
            else:
                where[path[-1]] = value
                sources[".".join(path)] = flag
    return out, sources


BUDGET_SUFFIXES = {"k": 1e3, "M": 1e6, "G": 1e9}


def parse_budget_option(text: str) -> dict[str, float]:
    """``--threshold-budget``'s value as the file's ``budget`` dict: env steps (``1.2e8``, ``120M``,
    ``500k``) or hours (``3h``). Raises SpecError naming the value and the forms allowed."""
    raw = text.strip()
    try:
        if raw.endswith("h"):
            value = float(raw[:-1])
            if math.isfinite(value) and value > 0:
                return {"hours": value}
        else:
            factor = BUDGET_SUFFIXES.get(raw[-1:], 1.0)
            value = float(raw[:-1] if raw[-1:] in BUDGET_SUFFIXES else raw) * factor
            if math.isfinite(value) and value > 0:
                return {"env_steps": value}
    except ValueError:
        pass
    raise SpecError(f"--threshold-budget: {text!r} is not allowed: env steps of the whole threshold stage "
                    "(a number > 0: 1.2e8, 120M, 500k) or hours (a number > 0 followed by h: 3h)")


# -- reading the file -------------------------------------------------------------------------------------

def _closest(key: str, valid: tuple[str, ...] | list[str]) -> str:
    return closest_hint(key, valid, fallback="allowed")


class _Reader:
    """Reads one section of the file, naming the file (or the command-line option) in every error."""

    def __init__(self, path: Path, section: str, data: Any, allowed: tuple[str, ...],
                 sources: Mapping[str, str] | None = None) -> None:
        self.path, self.section, self.sources = path, section, dict(sources or {})
        if not isinstance(data, dict):
            self.fail(f"must be a dict, got {type(data).__name__}")
        for key in data:
            if key not in allowed:
                self.fail(f"unknown key '{key}'{_closest(key, allowed)}")
        self.data = data

    def fail(self, message: str, key: str | None = None) -> None:
        dotted = f"{self.section}.{key}" if self.section and key else (key or "")
        if dotted in self.sources:
            raise SpecError(f"{self.sources[dotted]}: {message}")
        where = f"{self.section}: " if self.section else ""
        raise SpecError(f"{self.path}: {where}{message}")

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = ..., check=None, rule: str = "") -> Any:
        if key not in self.data:
            if default is ...:
                self.fail(f"missing required key '{key}'", key)
            return default
        value = self.data[key]
        ok = isinstance(value, kind) and not (isinstance(value, bool) and kind in (int, (int, float)))
        if not ok or (check is not None and not check(value)):
            self.fail(f"{key}={value!r} is not allowed{': ' + rule if rule else ''}", key)
        return value


def _plain(value: Any) -> bool:
    """True for values that travel to the workers and into the plan's JSON unchanged."""
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return all(_plain(v) for v in value)
    return value is None or isinstance(value, (bool, int, float, str))


def _is_range(value: Any) -> bool:
    """A return range: None, or [low, high] of two finite numbers (no booleans) with low < high."""
    if value is None:
        return True
    if len(value) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                                  for v in value):
        return False
    return value[0] < value[1]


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
    elif len(set(map(repr, values))) != len(values):
        raise SpecError(f"{path}: {section}: choice has duplicates: {list(values)}")
    return Domain(kind, tuple(values))


def _check_params(path: Path, where: str, params: dict[str, Any]) -> PPOConfig:
    """The resolved config of ``params``, or a SpecError saying where in the file it fails."""
    try:
        return resolve_config(params)
    except (ConfigError, ValueError) as exc:
        raise SpecError(f"{path}: {where}: {exc}") from None


def load_study(path: str | Path, overrides: Mapping[str, Any] | None = None,
               stages: tuple[str, ...] | None = None) -> StudySpec:
    """Run the file, read ``STUDY``, apply command-line ``overrides`` and validate every part; raises
    SpecError."""
    path = Path(path)
    if path.is_dir():
        raise SpecError(f"{path}: is a directory; give a search-space file such as search_spaces/hopper.py")
    if not path.is_file():
        raise SpecError(f"{path}: no such search-space file")
    try:
        namespace = runpy.run_path(str(path))
    except SystemExit as exc:  # a study file that calls sys.exit() must not end the runner
        raise SpecError(f"{path}: the file called sys.exit({exc.code!r}); a study file only defines STUDY") from None
    except Exception as exc:  # the file is user code: report its error, not ours
        raise SpecError(f"{path}: the file raised {type(exc).__name__}: {exc}") from None
    if "STUDY" not in namespace:
        raise SpecError(f"{path}: defines no STUDY dict (see study/spec.py for the format)")
    data, sources = apply_overrides(namespace["STUDY"], overrides or {}, stages)
    return parse_study(data, path, sources)


def _seed_plan(th: _Reader, seeds_per_trial: int) -> SeedPlan:
    raw = th.data.get("seeds", DEFAULT_SEEDS)
    if isinstance(raw, (list, tuple)):
        ok = len(raw) > 0 and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in raw)
        if not ok or len(set(raw)) != len(raw):
            th.fail(f"seeds={raw!r} is not allowed: a non-empty list of distinct integers >= 0, or "
                    "{'initial': N, 'step': N, 'max': N}", "seeds")
        return SeedPlan(initial=len(raw), max=len(raw), fixed=tuple(raw))
    plan = _Reader(th.path, "threshold.seeds", raw, ("initial", "step", "max"), th.sources)
    initial = plan.get("initial", int, DEFAULT_SEEDS["initial"], check=lambda v: v >= 1, rule="an integer >= 1")
    step = plan.get("step", int, DEFAULT_SEEDS["step"], check=lambda v: v >= 0, rule="an integer >= 0")
    most = plan.get("max", int, max(initial, DEFAULT_SEEDS["max"]), check=lambda v: v >= initial,
                    rule=f"an integer >= initial ({initial})")
    for key, value in (("initial", initial), ("step", step)):
        if value % seeds_per_trial:
            plan.fail(f"{key}={value} must be a multiple of seeds_per_trial={seeds_per_trial} (waves add "
                      "whole trials)", key)
    return SeedPlan(initial=initial, step=step, max=most)


def first_wave_steps(th: ThresholdStageSpec, rollout: int) -> int:
    """Env steps of the threshold stage's first wave: every cell of the grid x its seeds x the per-seed
    budget in whole rollouts (what a trial trains)."""
    return len(th.cells(th.p_grid)) * len(th.seeds.wave(0)) * math.ceil(th.budget_steps / rollout) * rollout


def _stage_budget(th: _Reader, stage: ThresholdStageSpec, rollout: int) -> StageBudget | None:
    """The threshold stage's ``budget``: {"env_steps": N} and/or {"hours": H}; the env steps must cover the
    first wave (every p, the controls, the first seeds), which always runs."""
    if "budget" not in th.data:
        return None
    raw = th.data["budget"]
    form = "{'env_steps': N} and/or {'hours': H}"
    if not isinstance(raw, dict) or not raw:
        th.fail(f"budget={raw!r} is not allowed: {form} (the cap on the whole threshold stage)", "budget")
    reader = _Reader(th.path, "threshold.budget", raw, ("env_steps", "hours"), th.sources)
    if "threshold.budget" in th.sources:  # an override's values are the option's, not the file's
        reader.sources.update({f"threshold.budget.{k}": th.sources["threshold.budget"] for k in raw})

    def positive(v: Any) -> bool:
        return math.isfinite(v) and v > 0

    steps = reader.get("env_steps", (int, float), None, check=positive, rule="a number of env steps > 0")
    hours = reader.get("hours", (int, float), None, check=positive, rule="a number of hours > 0")
    first = first_wave_steps(stage, rollout)
    if steps is not None and steps < first:
        reader.fail(f"env_steps={steps:g} is not allowed: at least the first wave's {steps_text(first)} "
                    f"({first} env steps: {len(stage.cells(stage.p_grid))} cells x {len(stage.seeds.wave(0))} "
                    f"seeds x {steps_text(math.ceil(stage.budget_steps / rollout) * rollout)}), which always runs",
                    "env_steps")
    return StageBudget(None if steps is None else float(steps), None if hours is None else float(hours))


def parse_study(data: Any, path: Path, sources: Mapping[str, str] | None = None) -> StudySpec:
    """Validate a STUDY dict (see the module docstring); ``sources``: keys set by command-line options."""
    top = _Reader(path, "", data, ("name", "env_id", "preset", "base", "cpus_per_trial", "seeds_per_trial",
                                   "max_failures", "max_concurrent", "tune", "threshold",
                                   "report_every_steps", "env_kwargs", "env_module", "return_range"), sources)
    name = top.get("name", str, check=lambda v: bool(v) and v.replace("-", "").replace("_", "").isalnum(),
                   rule="letters, digits, - and _ only")
    env_id = top.get("env_id", str)
    preset = top.get("preset", (str, type(None)), "paper")
    base = top.get("base", dict, {})
    env_kwargs = top.get("env_kwargs", dict, {}, check=lambda v: all(isinstance(k, str) for k in v) and _plain(v),
                         rule="a dict of gymnasium.make keyword arguments with plain values (numbers, strings, "
                              "booleans, None, lists and dicts of them)")
    env_module = top.get("env_module", (str, type(None)), None, check=lambda v: v is None or bool(v.strip()),
                         rule="a module name on PYTHONPATH or a .py file (relative to the study file)")
    if env_module and env_module.endswith(".py"):
        env_module = str((path.parent / env_module).resolve())  # workers import it by this path
    return_range = top.get("return_range", (list, tuple, type(None)), None, check=_is_range,
                           rule="[low, high]: two finite numbers with low < high, the lowest and highest "
                                "episode return the environment allows (or None)")
    cpus = top.get("cpus_per_trial", int, 1, check=lambda v: v >= 1, rule="an integer >= 1")
    per_trial = top.get("seeds_per_trial", int, DEFAULT_SEEDS_PER_TRIAL, check=lambda v: v >= 1,
                        rule="an integer >= 1")
    max_failures = top.get("max_failures", int, DEFAULT_MAX_FAILURES, check=lambda v: v >= 0,
                           rule="an integer >= 0")
    max_concurrent = top.get("max_concurrent", int, 0, check=lambda v: v >= 0,
                             rule="an integer >= 0 (0: as many trials as the CPUs allow)")
    report_every = top.get("report_every_steps", int, None, check=lambda v: v >= 0,
                           rule="an integer >= 0 (env steps per Tune report; 0: every update)")
    for key in SET_BY_STUDY:
        if key in base:
            top.fail(f"base: '{key}' is set by the study itself (env_id, the stage's seeds, budget and p)")
    spec_warnings: list[str] = []
    common = {"env_id": env_id, "preset": preset, **base}
    # Unknown keys in base fail here, naming the closest config key.
    base_config = _check_params(path, "base", common)
    rollout = base_config.rollout_steps
    threshold_budget = base_config.total_steps  # the preset's budget

    threshold_spec = None
    if "threshold" in data:
        th = _Reader(path, "threshold", data["threshold"], ("p_grid", "seeds", "budget_steps", "settings",
                                                             "margins", "arms", "arm_p_grid", "kl_estimate",
                                                             "budget", "settle"), sources)
        grid = th.get("p_grid", (list, tuple), list(DEFAULT_P_GRID), check=lambda v: len(v) > 0,
                      rule="a non-empty list of p")
        for p in grid:
            try:
                check_fraction(p)
            except ConfigError:
                th.fail(f"p_grid: {p!r} is not a fraction in (0, 1]", "p_grid")
        if len(set(grid)) != len(grid):
            th.fail(f"p_grid has duplicates: {list(grid)}", "p_grid")
        grid = tuple(sorted((float(p) for p in grid), reverse=True))
        if 1.0 not in grid:
            th.fail("p_grid must include 1.0: the vanilla baseline every p is compared with", "p_grid")
        seeds = _seed_plan(th, per_trial)
        threshold_budget = th.get("budget_steps", int, threshold_budget, check=lambda v: v >= rollout,
                                  rule=f"at least one rollout ({rollout} env steps)")
        settings = th.get("settings", str, "baseline", check=lambda v: v in THRESHOLD_SETTINGS,
                          rule=f"one of {', '.join(THRESHOLD_SETTINGS)}")
        try:
            margins = Margins.from_dict(th.get("margins", dict, {}), f"{path}: threshold.margins")
        except MarginError as exc:
            raise SpecError(str(exc)) from None
        arms = th.get("arms", (list, tuple), ["subsample"], check=lambda v: "subsample" in v and all(
            a in THRESHOLD_ARMS for a in v) and len(set(v)) == len(v),
            rule=f"a list of {', '.join(THRESHOLD_ARMS)} that includes subsample")
        arm_grid = th.get("arm_p_grid", (list, tuple), None,
                          check=lambda v: len(v) > 0 and all(p in grid and p < 1.0 for p in v),
                          rule=f"a non-empty list of the p < 1 in p_grid ({[p for p in grid if p < 1.0]})")
        if arm_grid is not None:
            if tuple(arms) == ("subsample",):
                th.fail("arm_p_grid needs a control arm (steps_matched or resampled) in arms", "arm_p_grid")
            arm_grid = tuple(sorted({float(p) for p in arm_grid}, reverse=True))
        for cell in ThresholdStageSpec(grid, seeds, threshold_budget, arms=tuple(arms),
                                       arm_p_grid=arm_grid).cells(grid):
            _check_params(path, "threshold: " + ", ".join(f"{k}={v}" for k, v in cell.items()), {**common, **cell})
        missing = [p for p in DEFAULT_P_GRID if p not in grid]
        if missing:
            spec_warnings.append(f"threshold.p_grid lacks {missing} of the recommended grid {list(DEFAULT_P_GRID)}")
        if seeds.max < 3:
            spec_warnings.append(f"threshold: {seeds.max} seed(s) per p; every verdict needs at least 3 seeds "
                                 "on each side and will say 'insufficient'")
        kl_estimate = th.get("kl_estimate", str, DEFAULT_KL_ESTIMATE, check=lambda v: v in KL_ESTIMATES,
                             rule=f"one of {', '.join(KL_ESTIMATES)}")
        settle = th.get("settle", (list, tuple), [p for p in DEFAULT_SETTLE if p in grid],
                        rule="a list of p < 1 from p_grid; [] for none")
        allowed_settle = [p for p in grid if p < 1.0]
        for p in settle:
            if isinstance(p, bool) or not isinstance(p, (int, float)) or p not in allowed_settle:
                th.fail(f"settle: {p!r} is not allowed: each p must be a p < 1 of p_grid ({allowed_settle})",
                        "settle")
        if len(set(settle)) != len(settle):
            th.fail(f"settle has duplicates: {list(settle)}", "settle")
        threshold_spec = ThresholdStageSpec(grid, seeds, threshold_budget, settings, margins, tuple(arms),
                                            kl_estimate, arm_grid,
                                            settle=tuple(sorted({float(p) for p in settle}, reverse=True)))
        threshold_spec = dataclasses.replace(threshold_spec, budget=_stage_budget(th, threshold_spec, rollout))

    tune_spec = None
    if "tune" in data:
        t = _Reader(path, "tune", data["tune"], ("space", "num_samples", "budget_steps", "seed",
                                                  "scheduler", "search"), sources)
        space_raw = t.get("space", dict)
        if not space_raw:
            t.fail("space is empty; name at least one config key to sweep", "space")
        space = {}
        for key, raw in space_raw.items():
            if key not in config_keys():
                t.fail(f"space: unknown config key '{key}'{_closest(key, config_keys())}")
            if key in ("env_id", "seed", "total_steps"):
                t.fail(f"space: '{key}' cannot be swept")
            space[key] = _domain(path, key, raw)
        if "subsample_fraction" not in space:
            space = {"subsample_fraction": Domain("choice", DEFAULT_P_GRID), **space}
        budget = t.get("budget_steps", int, max(rollout, threshold_budget // 2), check=lambda v: v >= rollout,
                       rule=f"at least one rollout ({rollout} env steps)")
        sched = _Reader(path, "tune.scheduler", t.data.get("scheduler", {}),
                        ("type", "grace_steps", "reduction_factor"), sources)
        search = _Reader(path, "tune.search", t.data.get("search", {}), ("type", "seed"), sources)
        tune_spec = TuneStageSpec(
            space=space,
            num_samples=t.get("num_samples", int, check=lambda v: v >= 1, rule="an integer >= 1"),
            budget_steps=budget,
            # numpy's default_rng (the trials' seeds, the searcher) takes no negative seed: say so here,
            # not after Ray started.
            seed=t.get("seed", int, 0, check=lambda v: v >= 0, rule="an integer >= 0"),
            scheduler=sched.get("type", str, "asha", check=lambda v: v in SCHEDULERS,
                                rule=f"one of {', '.join(SCHEDULERS)}"),
            grace_steps=sched.get("grace_steps", int, 0, check=lambda v: 0 <= v <= budget,
                                  rule=f"between 0 and budget_steps={budget}"),
            reduction_factor=float(sched.get("reduction_factor", (int, float), 3.0, check=lambda v: v > 1,
                                             rule="a number > 1")),
            search=search.get("type", str, "optuna", check=lambda v: v in SEARCHERS,
                              rule=f"one of {', '.join(SEARCHERS)}"),
            search_seed=search.get("seed", int, 0, check=lambda v: v >= 0, rule="an integer >= 0"),
        )
        # Every choice and both ends of every range (a range's values are its ends) must make a valid
        # config on their own.
        for key, dom in space.items():
            for value in dom.values:
                value = int(value) if dom.kind == "int" else value
                _check_params(path, f"tune.space.{key}={value!r}", {**common, key: value})
    if tune_spec is None and threshold_spec is None:
        top.fail("has neither a 'tune' nor a 'threshold' stage")
    return StudySpec(name=name, env_id=env_id, path=path, preset=preset, base=dict(base),
                     cpus_per_trial=cpus, seeds_per_trial=per_trial, max_failures=max_failures,
                     max_concurrent=max_concurrent, tune=tune_spec, threshold=threshold_spec,
                     report_every_steps=report_every, warnings=tuple(spec_warnings),
                     env_kwargs=dict(env_kwargs), env_module=env_module,
                     return_range=None if return_range is None else (float(return_range[0]), float(return_range[1])))


def smoke_variant(spec: StudySpec) -> StudySpec:
    """The local two-core test mode: same code path, tiny budgets, a few trials of both stages.

    Tune: 4 trials of at most 3 rollouts, ASHA grace one rollout and reduction factor 2. Threshold:
    p in {1.0, 0.75}, 2 seeds in one trial per p, 2 rollouts. One evaluation episode; evaluation and a
    Tune report after every update.
    """
    rollout = spec.rollout_steps()
    base = {**spec.base, "eval_episodes": 1, "eval_interval": rollout}
    tune_spec = spec.tune
    if tune_spec is None:
        tune_spec = TuneStageSpec(space={"subsample_fraction": Domain("choice", (1.0, 0.75))},
                                  num_samples=4, budget_steps=3 * rollout)
    tune_spec = dataclasses.replace(tune_spec, num_samples=min(4, tune_spec.num_samples),
                                    budget_steps=3 * rollout, grace_steps=rollout, reduction_factor=2.0)
    margins = spec.threshold.margins if spec.threshold is not None else Margins()
    threshold_spec = ThresholdStageSpec((1.0, 0.75), SeedPlan(initial=2, max=2, fixed=(0, 1)), 2 * rollout,
                                        margins=margins)
    return dataclasses.replace(spec, name=f"{spec.name}-smoke", base=base, tune=tune_spec,
                               threshold=threshold_spec, cpus_per_trial=1, seeds_per_trial=2,
                               report_every_steps=None)


def steps_text(steps: float) -> str:
    """1_200_000 -> '1.2M', 600_000 -> '600k'."""
    if steps >= 1e6:
        return f"{steps / 1e6:.3g}M"
    if steps >= 1e3:
        return f"{steps / 1e3:.3g}k"
    return f"{int(steps)}"
