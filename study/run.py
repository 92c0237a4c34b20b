"""``python -m study.run SEARCH_SPACE_FILE``: run a study's tune and threshold stages on Ray Tune.

Embedded defaults: a local Ray with the machine's cores, MLflow at ``sqlite:///mlflow.db`` in the working
directory (a plain ``mlflow ui`` there shows the study) and Tune storage in ``./ray_results`` (so an
interrupted study can be resumed with ``--resume``). ``--smoke`` is the local two-core test mode.

Exit codes: 0 done; 1 done, but trials failed for good (named in the output; ``--resume`` retries
them); 2 bad input (a one-line ``error:``, before Ray starts; with ``--resume`` also after a rerun tune
stage chose settings that change the threshold stage's plan); 130 interrupted (``--resume`` continues).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

# Tune's default CSV and TensorBoard loggers would duplicate what MLflow records (and TensorBoard cannot
# take the per-seed history); only the JSON logger is kept. The snapshot warning fires on every tiny
# smoke trial.
os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")
os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
# Tune's newer console output ignores verbose=0 and prints a configuration box per run; the study prints
# its own progress lines (study.progress).
os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")

from records import names as N  # noqa: E402
from study.preflight import (PreflightError, check_env, check_storage_path, check_tracking_uri,  # noqa: E402
                             claim_experiment, existing_file, is_uri, positive_int, study_lock)
from study.spec import SpecError, StudySpec, load_study, smoke_variant, steps_text  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RECORDED_PACKAGES: tuple[str, ...] = ("torch", "numpy", "gymnasium", "mujoco", "ray", "mlflow", "optuna")
"""Packages whose versions every trial run records."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m study.run", description=__doc__.split("\n")[0])
    parser.add_argument("file", type=existing_file, help="search-space file, e.g. search_spaces/hopper.py")
    parser.add_argument("--stage", choices=N.STAGES, help="run one stage only (default: both)")
    parser.add_argument("--smoke", action="store_true",
                        help="local two-core test mode: tiny budgets, a few trials of both stages")
    parser.add_argument("--address", default=None,
                        help="Ray cluster address (default: $RAY_ADDRESS, else a local Ray)")
    parser.add_argument("--num-cpus", type=positive_int, default=None,
                        help="CPUs of the local Ray (default: all; --smoke: 2); not with --address")
    parser.add_argument("--tracking-uri", default=None,
                        help=f"MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else {N.DEFAULT_TRACKING_URI})")
    parser.add_argument("--storage-path", default=None,
                        help="Tune storage: a folder every node can reach, or a URI such as s3://... "
                             "(default: ./ray_results)")
    parser.add_argument("--dry-run", action="store_true",
                        help="print the plan and a wall-time estimate from a rate measured here in seconds; no Ray")
    parser.add_argument("--plan-from", type=Path, metavar="PATH", default=None,
                        help="with --dry-run: the power plan's figures from this summary.json folder "
                             "(results/hopper) or study archive (results/hopper/archive); default: the study's "
                             "own runs, else the committed study of its environment")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted study")
    parser.add_argument("--extend", action="store_true",
                        help="--resume a study, finished or not, whose file now plans more seeds per p (a larger "
                             "seeds max, budget or settle list; nothing else changed): the waves that ran are "
                             "kept and the new plan's waves are added")
    overrides = parser.add_argument_group("overrides of the study file (checked like its keys)")
    overrides.add_argument("--name", help="the study's name (MLflow experiment, storage folder)")
    overrides.add_argument("--num-samples", type=int, metavar="N", help="tune.num_samples")
    overrides.add_argument("--budget-steps", type=int, metavar="N", help="budget_steps of every stage run")
    overrides.add_argument("--seeds", type=int, nargs="+", metavar="S", help="threshold.seeds as a fixed list")
    overrides.add_argument("--threshold-budget", metavar="B",
                           help="threshold.budget, the cap on the whole threshold stage: env steps (1.2e8, "
                                "120M) or hours at its measured rate (3h); a resume may change it")
    overrides.add_argument("--p-grid", type=float, nargs="+", metavar="P", help="threshold.p_grid")
    overrides.add_argument("--seeds-per-trial", type=int, metavar="S", help="seeds a trial trains together")
    overrides.add_argument("--max-concurrent", type=int, metavar="N", help="trials at once (0: as many as fit)")
    return parser


OVERRIDE_OPTIONS = ("name", "num_samples", "budget_steps", "seeds", "p_grid", "seeds_per_trial", "max_concurrent",
                    "threshold_budget")
DEFINING_OPTIONS = ("smoke", "name", "num_samples", "budget_steps", "seeds", "p_grid", "seeds_per_trial")
"""The options that change which study runs (with the file): a ``--resume`` must give the same ones."""
STARTED_FILE = "started.json"
"""``<storage>/<name>/started.json``: the command line that started the study (for the printed hints)."""
BY_FILE = ".started-by-file"
"""``<storage>/.started-by-file/<hash of the study file's path>.json``: the studies started from a file."""


# -------------------------------------------------------------------------------------- the command
def _flag(option: str) -> str:
    return "--" + option.replace("_", "-")


def study_argv(args: argparse.Namespace, tracking_uri: str, storage: str) -> list[str]:
    """The ``python -m study.run`` arguments (no --resume, no --dry-run) that start this study again as it
    was started: the file, --stage, --smoke, every override, the cluster options given, and the tracking
    URI and storage when they are not the defaults (absolute, so the command works from any folder)."""
    from records.store import resolve_tracking_uri

    out = [str(args.file)]
    if args.stage:
        out += ["--stage", args.stage]
    if args.smoke:
        out.append("--smoke")
    for option in OVERRIDE_OPTIONS:
        value = getattr(args, option)
        if value is None:
            continue
        out += [_flag(option), *(map(repr, value) if isinstance(value, list) else [str(value)])]
    if args.address:
        out += ["--address", args.address]
    if args.num_cpus:
        out += ["--num-cpus", str(args.num_cpus)]
    if tracking_uri != resolve_tracking_uri(N.DEFAULT_TRACKING_URI):
        out += ["--tracking-uri", tracking_uri]
    if storage != str(Path("ray_results").resolve()):
        out += ["--storage-path", storage]
    return out


def command_text(argv: list[str], resume: bool = True) -> str:
    import shlex

    return "python -m study.run " + shlex.join(argv + (["--resume"] if resume else []))


def _defining(args: argparse.Namespace) -> dict[str, Any]:
    """The options of a start that a resume must repeat (the file may move; its content is the plan's check)."""
    return {k: getattr(args, k) for k in DEFINING_OPTIONS}


def _by_file_path(storage: str, file: Path) -> Path:
    import hashlib

    digest = hashlib.sha256(str(Path(file).resolve()).encode()).hexdigest()[:16]
    return Path(storage) / BY_FILE / f"{digest}.json"


def _read_json(path: Path) -> Any:
    import json

    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def check_resume_command(spec: StudySpec, args: argparse.Namespace, storage: str) -> str | None:
    """Why this ``--resume`` is not the study it names, with the command that continues that study; None
    when it is (or nothing says otherwise: no record, or a URI storage, which keeps no record).

    A study's record (``<storage>/<name>/started.json``) holds the command that started it; a resume whose
    file or defining options (--name, --smoke, the stage overrides) differ would continue another plan
    or start a new study. Without a record for this name, the studies started from the same file in this
    storage are named: a resume that left out ``--name`` would otherwise start the file's default study.
    What the file itself says is not compared here: an edited file is the plan check's (PlanChanged)."""
    if is_uri(storage):
        return None
    record = _read_json(Path(storage) / spec.name / STARTED_FILE)
    if isinstance(record, dict):
        if record.get("defining") == _defining(args):
            return None
        return (f"study '{spec.name}' was started with other options than this --resume gives; continue it "
                f"with: {command_text(record['argv'])}")
    started = _read_json(_by_file_path(storage, args.file))
    if isinstance(started, dict) and started:
        commands = "; ".join(command_text(argv) for argv in started.values())
        return (f"no study '{spec.name}' to resume in {storage}, but {args.file} started "
                f"{', '.join(repr(n) for n in started)} there; continue with: {commands}")
    return None


def record_start(spec: StudySpec, args: argparse.Namespace, argv: list[str], storage: str) -> None:
    """Write the study's record and add it to its file's list (local storage only)."""
    import json

    if is_uri(storage):
        return
    folder = Path(storage) / spec.name
    folder.mkdir(parents=True, exist_ok=True)
    (folder / STARTED_FILE).write_text(json.dumps({"argv": argv, "defining": _defining(args)}, indent=1))
    index = _by_file_path(storage, args.file)
    index.parent.mkdir(parents=True, exist_ok=True)
    started = _read_json(index)
    started = started if isinstance(started, dict) else {}
    started[spec.name] = argv
    index.write_text(json.dumps(started, indent=1))


# ---------------------------------------------------------------------------------------------- plan
@dataclass
class StagePlan:
    """What one stage will run."""

    stage: str
    trials: int
    seed_runs: int
    budget_steps: int
    max_env_steps: int
    notes: list[str] = field(default_factory=list)


def plan(spec: StudySpec, stages: tuple[str, ...]) -> list[StagePlan]:
    from study.stages.common import stage_intervals, tune_seeds
    from study.stages.tune import search_used, tune_trials
    from trainables.trial_config import updates_per_report

    def report_note(budget: int) -> str:
        rollout = spec.rollout_steps()
        report_steps, every = stage_intervals(spec, budget)
        updates = updates_per_report(report_steps, rollout)
        return (f"a Tune report every {updates} update(s) ({steps_text(updates * rollout)} env steps), "
                f"a checkpoint every {every} report(s)")

    plans = []
    if "tune" in stages and spec.tune is not None:
        t = spec.tune
        notes = [f"sweeps {', '.join(f'{k} {d.kind} {list(d.values)}' for k, d in t.space.items())}",
                 f"search {search_used(t)}, scheduler {t.scheduler}"
                 + (f" (time attr env_steps, grace {steps_text(t.grace)}, reduction {t.reduction_factor:g})"
                    if t.scheduler == "asha" else ""),
                 f"each trial trains seeds {tune_seeds(spec)} together; ranked by their mean eval_return",
                 report_note(t.budget_steps)]
        trials = tune_trials(t)  # an enumerated space runs each configuration once
        runs = trials * spec.seeds_per_trial
        plans.append(StagePlan("tune", trials, runs, t.budget_steps, runs * t.budget_steps, notes))
    if "threshold" in stages and spec.threshold is not None:
        th = spec.threshold
        first = th.num_trials
        trials = len(th.cells(th.p_grid)) * -(-len(th.seeds.wave(0)) // spec.seeds_per_trial)
        notes = [f"p grid {list(th.p_grid)} x {th.seeds.describe()}, no early stopping"
                 + (f", with the {' and '.join(a for a in th.arms if a != 'subsample')} control(s) at p = "
                    + ", ".join(f"{p:g}" for p in th.control_ps) if th.control_ps else ""),
                 f"settings: {th.settings}; {seeds_per_trial_text(spec.seeds_per_trial, len(th.seeds.wave(0)))}",
                 report_note(th.budget_steps)]
        if th.seeds.looks > 1:
            notes.append(f"first wave {first} seed runs; at most {th.max_seed_runs} if every p stays open")
        if th.budget is not None:
            from study.spec import first_wave_steps

            notes.append(f"budget: {th.budget.describe()} for the whole stage (the first wave "
                         f"{steps_text(first_wave_steps(th, spec.rollout_steps()))}); no wave starts that would "
                         "pass it")
        most = th.max_seed_runs * th.budget_steps
        if th.budget is not None and th.budget.env_steps is not None:
            most = min(most, int(th.budget.env_steps))  # no wave starts that would pass the budget
        plans.append(StagePlan("threshold", trials, first, th.budget_steps, most, notes))
    return plans


def seeds_per_trial_text(per_trial: int, seeds: int) -> str:
    """How a p's ``seeds`` of one wave split into trials of ``per_trial``: "3 seed(s) per trial" for 3 seeds
    (a trial never holds more seeds than the wave gives), "5 seed(s) per trial (and one of 2)" for 7."""
    if seeds <= per_trial:
        return f"{seeds} seed(s) per trial"
    rest = seeds % per_trial
    return f"{per_trial} seed(s) per trial" + (f" (and one of {rest})" if rest else "")


def measure_rate(spec: StudySpec, seconds: float = 3.0, settings: dict[str, Any] | None = None) -> float:
    """Summed env steps per second of one trial (``seeds_per_trial`` seeds) of the study's base config at
    p = 1 (with ``settings`` over it), measured on this machine with the learner a trial uses (no Ray),
    evaluations included.

    The first update (set-up and the first evaluation) is left out of the timing; the training rate is
    then measured for about ``seconds`` without evaluations, and the measured cost of one evaluation of
    every seed is added once per ``eval_interval`` env steps. p < 1 trains faster (fewer transitions in
    the update), so this bounds the rate from below.
    """
    import torch
    from threadpoolctl import threadpool_limits

    from trainables.ppo.learner import make_learner
    from trainables.trial_config import trial_configs

    torch.set_num_threads(spec.cpus_per_trial)
    with threadpool_limits(limits=spec.cpus_per_trial, user_api="blas"):
        configs = trial_configs({**spec.base_params(), **(settings or {}), "total_steps": 10**12,
                                 "seeds": list(range(spec.seeds_per_trial))})
        learner = make_learner(configs, env_factory=spec.env_factory())
        learner.train_iteration()
        eval_seconds = learner.last_timings.get("eval", 0.0)
        first = learner.env_steps
        training = 0.0
        while training < seconds:
            start = time.perf_counter()
            learner.train_iteration()
            training += time.perf_counter() - start - learner.last_timings.get("eval", 0.0)
        steps = (learner.env_steps - first) * len(configs)
        learner.close()
    per_step = training / steps + eval_seconds / (configs[0].eval_interval * len(configs))
    return 1.0 / per_step


@dataclass(frozen=True)
class RateModel:
    """Seconds per env step of a trial as a + b x config_cost (``study.stages.tune.config_cost``: width and
    epochs), from the rates measured at the base settings and at the tune space's costliest configuration;
    without a swept width or epochs (or equal costs) every configuration takes the base's time."""

    base: dict[str, Any]
    a: float
    b: float

    def seconds_per_step(self, settings: dict[str, Any] | None = None) -> float:
        from study.stages.tune import config_cost

        return self.a + self.b * config_cost({**self.base, **(settings or {})})

    def mean_seconds_per_step(self, configurations: list[dict[str, Any]]) -> float:
        """A tune stage's seconds per env step: each configuration's share of the trials at its own rate."""
        return sum(self.seconds_per_step(c) for c in configurations) / len(configurations)


def tune_configurations(spec: StudySpec) -> list[dict[str, Any]]:
    """The tune space's configurations of width and epochs (those swept), every combination; [{}] when it
    sweeps neither."""
    import itertools

    from study.stages.tune import COST_KEYS

    t = spec.tune
    swept = [k for k in COST_KEYS if t is not None and k in t.space and t.space[k].kind == "choice"]
    return [dict(zip(swept, values)) for values in itertools.product(*(t.space[k].values for k in swept))]


def rate_model(spec: StudySpec) -> tuple[RateModel, float, dict[str, Any]]:
    """(the model, the base rate, the costliest tune configuration of width and epochs)."""
    from study.stages.tune import config_cost

    base = spec.base_config().to_dict()
    rate = measure_rate(spec)
    configurations = sorted(tune_configurations(spec), key=lambda c: config_cost({**base, **c}))
    costliest = configurations[-1]
    # The second point: the costliest configuration, or the cheapest where the base is the costliest.
    other = costliest if config_cost({**base, **costliest}) > config_cost(base) else configurations[0]
    here, there = config_cost(base), config_cost({**base, **other})
    if not other or here == there:
        return RateModel(base, 1.0 / rate, 0.0), rate, costliest
    slope = (1.0 / measure_rate(spec, settings=other) - 1.0 / rate) / (there - here)
    slope = max(0.0, slope)  # a noisy measurement must not make a costlier configuration cheaper
    return RateModel(base, 1.0 / rate - slope * here, slope), rate, costliest


def print_estimate(spec: StudySpec, plans: list[StagePlan], num_cpus: int) -> float:
    """Wall-time estimate per stage from short measured rates: the tune stage's configurations each at
    their own modelled rate (:class:`RateModel`), the threshold stage at the base settings and, when the
    tune stage can choose another width or epochs, at its costliest configuration as the upper end.
    Returns the threshold stage's estimated env steps per second on the machine (the power plan's rate
    when it has no measured one)."""
    from study.progress import duration_text

    model, rate, costliest = rate_model(spec)
    slots = max(1, num_cpus // spec.cpus_per_trial)
    print(f"  rough estimate: one trial of {spec.seeds_per_trial} seed(s) trains {spec.env_id} at {rate:,.0f} "
          f"env steps/s here (3 s alone after its first update, p = 1, early training, evaluations included); "
          f"{slots} trial(s) at a time on {num_cpus} CPUs")
    print(f"    rate model: seconds per env step = {model.a:.4g} + {model.b:.4g} x (update_epochs + 1) x d_model^2")
    upper = 1.0
    if model.b > 0 and model.seconds_per_step(costliest) > model.seconds_per_step() * 1.05:
        upper = model.seconds_per_step(costliest) / model.seconds_per_step()
        print(f"    at the tune space's costliest configuration ({', '.join(f'{k} {v}' for k, v in costliest.items())}) "
              f"{1 / model.seconds_per_step(costliest):,.0f} env steps/s: the threshold stage runs up to "
              f"{upper:.1f}x longer if the tune stage chooses it")
    configurations = tune_configurations(spec)
    total = first_wave = 0.0
    for p in plans:
        if p.stage == "tune":
            seconds = p.max_env_steps * model.mean_seconds_per_step(configurations) / min(slots, p.trials)
        else:
            seconds = p.max_env_steps * model.seconds_per_step() / min(slots, p.trials)
        total += seconds
        if p.stage == "threshold" and spec.threshold and spec.threshold.seeds.looks > 1:
            wave = p.seed_runs * p.budget_steps * model.seconds_per_step() / min(slots, p.trials)
            first_wave += wave
            span = f"{duration_text(wave)}" + (f" to {duration_text(wave * upper)}" if upper > 1.05 else "")
            print(f"    stage threshold: about {span} for the first wave, "
                  f"{duration_text(seconds)} at most with the base settings (if every wave runs for every p)")
            continue
        first_wave += seconds
        bound = " at most (ASHA stops weak trials earlier)" if p.stage == "tune" else ""
        print(f"    stage {p.stage}: about {duration_text(seconds)}{bound}")
    if first_wave != total:
        print(f"    whole study: about {duration_text(first_wave)} with the first wave, {duration_text(total)} at "
              "most, plus Ray start-up and Tune's overhead (a few %)")
    else:
        print(f"    whole study: about {duration_text(total)}, plus Ray start-up and Tune's overhead (a few %)")
    print_correction(plans, model, slots, configurations, name=spec.name)
    return slots / model.seconds_per_step()


def print_power_plan(spec: StudySpec, plan_from: Path | None, tracking_uri: str, rate: float | None) -> None:
    """The dry run's power plan (study.power_plan); raises SpecError for a --plan-from without figures."""
    from study.power_plan import plan_lines, plan_source

    source = plan_source(spec, plan_from, tracking_uri)
    if source is None:
        print("  power plan: no figures yet (no runs of this study, no committed study of "
              f"{spec.env_id}); --plan-from names a summary.json folder or an archive")
        return
    where = f"the dry run's estimate, {rate:,.0f} env steps/s on this machine" if rate else ""
    for line in plan_lines(spec, source, rate, where):
        print(f"  {line}")


RESULTS = Path(__file__).resolve().parents[1] / "results"
"""The committed studies whose records hold their dry run's estimate beside the real times."""


def print_correction(plans: list[StagePlan], model: RateModel, slots: int,
                     configurations: list[dict[str, Any]] | None = None, results: Path = RESULTS,
                     name: str | None = None) -> None:
    """The estimate corrected by the real / estimate ratio of the committed default studies
    (study.results.estimate_ratios): the study ``name``'s own where it has one, else their median: the short measurement leaves out what grows later in training
    (longer evaluation episodes), trials slowing each other down and Tune's own work, which add up to
    more than the 25% a rough estimate may miss. The threshold stage is corrected at the base settings."""
    from study.progress import duration_text
    from study.results import estimate_ratios

    ratios = estimate_ratios(results) if results.is_dir() else {}
    if not any(ratios.values()):
        return
    # The study's own earlier ratio where it has one (the error differs between environments: CartPole's
    # short episodes grow to 500-step evaluations, a costlier choice weighs on Acrobot), else the median.
    factors = {k: dict(v).get(name, statistics.median(r for _, r in v)) for k, v in ratios.items() if v}
    seen = "; ".join(f"{k.replace('_', ' ')} " + ", ".join(f"{n} {r:.2f}" for n, r in v) for k, v in ratios.items() if v)
    configurations = configurations or [{}]
    corrected = 0.0
    for p in plans:
        if p.stage == "tune":
            corrected += (factors.get("tune", max(factors.values())) * p.max_env_steps
                          * model.mean_seconds_per_step(configurations) / min(slots, p.trials))
        else:
            corrected += (factors.get("first_wave", max(factors.values())) * p.seed_runs * p.budget_steps
                          * model.seconds_per_step() / min(slots, p.trials))
    print(f"    corrected by the real / estimate ratios of the committed studies ({seen}; results/*/record.md): "
          f"the whole study with its first wave about {duration_text(corrected)}")


SET_PER_RUN = ("env_id", "method", "subsample_fraction", "seed", "total_steps")
"""Config names each stage sets per trial (its p, seeds and budget), left out of the hyperparameter lines."""


def hyperparameter_lines(spec: StudySpec) -> list[str]:
    """The resolved hyperparameters every trial starts from (p = 1, before a tune stage's choice), and the
    environment's kwargs and module when the study sets them."""
    source = (f"the '{spec.preset}' preset for {spec.env_id}" if spec.preset is not None
              else "no preset: the PPOConfig defaults")
    resolved = spec.base_config().to_dict()
    parts = [f"{k} {v}" for k, v in resolved.items() if k not in SET_PER_RUN]
    head = f"hyperparameters at p = 1 ({source}{', with the file' + chr(39) + 's base' if spec.base else ''}): "
    lines = [head.rstrip()]
    for part in parts:  # whole "name value" items per line
        if len(lines) == 1 or len(lines[-1]) + len(part) + 2 > 110:
            lines.append("  " + part)
        else:
            lines[-1] += ", " + part
    if spec.env_kwargs or spec.env_module:
        lines.append(f"environment: gymnasium.make({spec.env_id!r}"
                     + "".join(f", {k}={v!r}" for k, v in spec.env_kwargs.items()) + ")"
                     + (f" after importing {spec.env_module}" if spec.env_module else ""))
    return lines


def return_range_line(spec: StudySpec) -> str:
    """The return range the analysis' ceiling guard will use: declared, else inferred (a time limit x a
    bounded per-step reward, trainables.envs.return_cap), else none known (docs/analysis.md, "Margins")."""
    if spec.return_range is not None:
        return f"return range: {spec.return_range[0]:g} to {spec.return_range[1]:g} (declared)"
    from trainables.envs import return_cap

    try:
        cap = return_cap(spec.env_id, spec.env_kwargs, spec.env_module)
    except (ValueError, ImportError) as exc:  # the preflight says what is wrong with the environment
        return f"return range: none inferred ({exc})"
    if cap.known:
        return f"return range: {cap.low:g} to {cap.high:g} ({cap.why})"
    return (f"return range: none known ({cap.why}); declare \"return_range\" if it has one, else the analysis "
            "guards only a best value every seed of a p ends at")


def print_plan(spec: StudySpec, plans: list[StagePlan]) -> None:
    print(f"study '{spec.name}' on {spec.env_id} (preset {spec.preset}) from {spec.path}")
    for line in hyperparameter_lines(spec):
        print(f"  {line}")
    if spec.threshold is not None:
        print(f"  {return_range_line(spec)}")
    for p in plans:
        print(f"  stage {p.stage}: {p.trials} trials ({p.seed_runs} seed runs) x up to "
              f"{steps_text(p.budget_steps)} env steps = at most {steps_text(p.max_env_steps)} env steps")
        for note in p.notes:
            print(f"    {note}")
    for warning in spec.warnings:
        print(f"  warning: {warning}")


# ------------------------------------------------------------------------------------- reproducibility
def reproducibility_record() -> dict[str, str]:
    """Tags every trial run carries: package versions and the project's git commit (and whether the
    working tree had uncommitted changes)."""
    record = {}
    for package in RECORDED_PACKAGES:
        try:
            record[N.TAG_REPRO_PREFIX + package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            record[N.TAG_REPRO_PREFIX + package] = "not installed"
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10)
        if commit.returncode == 0:
            record[N.TAG_REPRO_COMMIT] = commit.stdout.strip()
            record[N.TAG_REPRO_DIRTY] = str(bool(dirty.stdout.strip())).lower()
    except (OSError, subprocess.TimeoutExpired):
        pass
    record.setdefault(N.TAG_REPRO_COMMIT, "unknown (not a git checkout)")
    return record


# --------------------------------------------------------------------------------------------- main
def _start_ray(init_ray: Any, address: str | None, num_cpus: int | None) -> None:
    """``init_ray``, with a Ctrl-C during Ray's start-up kept and raised once Ray is up.

    A SIGINT that arrives while ``ray.init`` starts its processes was seen to be lost now and then (the
    study then ran to its end); holding it in a flag makes the interruption certain, a few seconds late.
    """
    import signal

    pressed: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: pressed.append(signum))
    try:
        init_ray(address, num_cpus)
    finally:
        signal.signal(signal.SIGINT, previous)
    if pressed:
        raise KeyboardInterrupt


def error(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def quiet_libraries() -> None:
    """No MLflow INFO lines (database creation), no Optuna "study created" line in a normal run."""
    import logging

    logging.getLogger("mlflow").setLevel(logging.WARNING)
    logging.getLogger("alembic").setLevel(logging.WARNING)
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.resume = args.resume or args.extend  # an extension continues the study
    overrides = {k: getattr(args, k) for k in OVERRIDE_OPTIONS}
    stages_asked = (args.stage,) if args.stage else None
    try:
        spec = load_study(args.file, overrides, stages_asked)
        # Registered (after env_module), made with env_kwargs, supported spaces: before Ray, whatever the preset.
        check_env(spec.env_id, spec.env_kwargs, spec.env_module)
    except (SpecError, PreflightError) as exc:
        return error(str(exc))
    if args.plan_from is not None and not args.dry_run:
        return error(f"--plan-from {args.plan_from}: allowed only with --dry-run (it prices the plan before a run)")
    if args.smoke:
        spec = smoke_variant(spec)
    if args.stage and args.stage not in spec.stages:
        return error(f"{spec.path} has no '{args.stage}' stage; stages there: {', '.join(spec.stages)}")
    stages = stages_asked or spec.stages
    plans = plan(spec, stages)
    print_plan(spec, plans)
    if args.dry_run:
        address = args.address or os.environ.get("RAY_ADDRESS")
        num_cpus = args.num_cpus or (2 if args.smoke else os.cpu_count() or 1)
        if address:
            print(f"  (cluster at {address}: its size is not queried in a dry run; the estimate assumes "
                  f"{num_cpus} CPUs, set --num-cpus to the cluster's)")
        rate = print_estimate(spec, plans, num_cpus)
        if "threshold" in stages and spec.threshold is not None and not args.smoke:
            from records.store import resolve_tracking_uri

            try:
                print_power_plan(spec, args.plan_from, resolve_tracking_uri(args.tracking_uri), rate)
            except SpecError as exc:
                return error(str(exc))
        return 0

    from records.store import resolve_tracking_uri

    quiet_libraries()
    tracking_uri = resolve_tracking_uri(args.tracking_uri)
    storage = args.storage_path or "ray_results"
    if not is_uri(storage):
        storage = str(Path(storage).expanduser().resolve())  # "~/results" as the preflight and the lock read it
    try:
        # Seconds, not minutes: an unreachable or read-only store or storage fails here, before Ray.
        check_tracking_uri(tracking_uri)
        check_storage_path(storage)
        with study_lock(storage, spec.name):
            return run_study(spec, stages, args, tracking_uri, storage)
    except PreflightError as exc:
        return error(str(exc))


def run_study(spec: StudySpec, stages: tuple[str, ...], args: argparse.Namespace, tracking_uri: str,
              storage: str) -> int:
    """Everything after the checks of the file: state, fingerprints, Ray, the stages, the report."""
    from mlflow.tracking import MlflowClient

    from study.stages.common import Context, PlanChanged, StudyInterrupted, check_resumable
    from study.stages.recovery import recover_state
    from study.stages.threshold import run_threshold, threshold_plan
    from study.stages.tune import run_tune, tune_plan
    from study.state import StudyState
    from study.tracking import get_or_create_experiment
    from trainables.trial_config import standalone_command

    argv = study_argv(args, tracking_uri, storage)
    if args.resume:
        problem = check_resume_command(spec, args, storage)
        if problem:
            return error(problem)
    state = StudyState.load(storage, spec.name)
    has_state = bool(state.stages)
    ctx = Context(spec, storage, tracking_uri, "", state, args.resume, reproducibility_record(),
                  standalone_command, extend=args.extend)
    if args.resume and not state.stages:
        # No study state on the storage (a new machine, a wiped ray_results): continue from MLflow's record.
        for note in recover_state(ctx):  # saved below, once the resume is accepted
            print(f"[resume] {note}")
    # A changed study is never resumed silently: compare the plans before Ray starts. The threshold plan
    # depends on the tune stage's choice, so it is compared here only when the tune stage will not run
    # again; otherwise run_threshold compares it once the tune stage has chosen.
    tune_done = args.resume and _finished(state, N.STAGE_TUNE)
    try:
        if "tune" in stages and spec.tune is not None:
            check_resumable(ctx, N.STAGE_TUNE, tune_plan(spec))
        if "threshold" in stages and spec.threshold is not None and ("tune" not in stages or tune_done):
            check_resumable(ctx, N.STAGE_THRESHOLD, threshold_plan(spec, _tune_choice(state)))
    except PlanChanged as exc:
        return error(str(exc))
    try:
        # After the plan checks: a refused resume leaves the experiment's owner as it was.
        claim_experiment(tracking_uri, spec.name, storage, args.resume, has_state)
    except PreflightError as exc:
        return error(str(exc))
    if ctx.state.stages and not has_state:
        # Recovered from MLflow: only an accepted resume writes it (a refused one, an edited study on a
        # fresh machine, must not leave a state that would make this storage look like another study's).
        ctx.save_state()
    record_start(spec, args, argv, storage)
    start = time.monotonic()
    failed: list[str] = []
    from study.ray_setup import init_ray

    address = args.address or os.environ.get("RAY_ADDRESS")
    try:
        # Inside the try: Ctrl-C while the experiment is created or Ray starts is an interruption too.
        ctx.experiment_id = get_or_create_experiment(MlflowClient(tracking_uri), spec.name)
        _start_ray(init_ray, address, args.num_cpus or (2 if args.smoke and not address else None))
        if "tune" in stages:
            if tune_done:
                previous = state.stages[N.STAGE_TUNE]
                print(f"[tune] finished before (MLflow run {previous.mlflow_run_id}); using its best settings per p")
            else:
                run_tune(ctx)
                failed += state.stages[N.STAGE_TUNE].failed_trials
        if "threshold" in stages:
            if args.resume and _finished(state, N.STAGE_THRESHOLD) and not _extended(ctx, state, spec):
                previous = state.stages[N.STAGE_THRESHOLD]
                print(f"[threshold] finished before (MLflow run {previous.mlflow_run_id}); nothing to run")
            else:
                failed += run_threshold(ctx, _tune_choice(state)).failed
            _report(spec, tracking_uri)
    except (KeyboardInterrupt, StudyInterrupted) as exc:
        _mark_interrupted(ctx, stages)
        print(f"\ninterrupted ({str(exc) or 'Ctrl-C'}); continue with: {command_text(argv)}", file=sys.stderr)
        return 130
    except PlanChanged as exc:
        # Raised by run_threshold before its stage run is reopened: that run is left as it was (its
        # state says what it was), and the tune stage run ended normally.
        return error(str(exc))
    except PreflightError:
        raise  # a bad cluster address or token, before any stage ran: main prints it (exit 2)
    except Exception as exc:
        _mark_failed(ctx, stages, f"{type(exc).__name__}: {exc}")
        raise
    finally:
        import ray

        ray.shutdown()
    _summary(spec, tracking_uri, storage, time.monotonic() - start, ctx.experiment_id)
    if failed:
        print(f"\n{len(failed)} trial(s) failed for good; the report counts only complete seeds. Retry them "
              f"with: {command_text(argv)}", file=sys.stderr)
        same = same_failure(failed)
        if same:
            print(f"note: all {len(failed)} failed trials failed with the same error ({same}); if it is "
                  "deterministic (a bug, a setting, the environment or its env_kwargs / env_module), the retry "
                  "fails the same way: change what it names first", file=sys.stderr)
        return 1
    return 0


def same_failure(failed: list[str]) -> str | None:
    """The one error every failed trial ended with ("<trial> (p=..., seeds ...): <error>" lines), if there
    are at least two and they share it; else None."""
    reasons = {line.split("): ", 1)[-1] for line in failed}
    return next(iter(reasons)) if len(failed) > 1 and len(reasons) == 1 else None


def _finished(state: Any, stage: str) -> bool:
    """True when the state file says the stage finished (no trial failed for good)."""
    from study.state import FINISHED

    previous = state.stages.get(stage)
    return previous is not None and previous.status == FINISHED


def _extended(ctx: Any, state: Any, spec: StudySpec) -> bool:
    """True when --extend meets a threshold stage whose plan the study file has grown (run it again: its
    finished waves are kept)."""
    from study.stages.threshold import threshold_plan
    from study.state import fingerprint

    return bool(ctx.extend) and state.stages[N.STAGE_THRESHOLD].fingerprint != fingerprint(
        threshold_plan(spec, _tune_choice(state)))


def _tune_choice(state: Any) -> dict[str, dict[str, Any]] | None:
    tune_state = state.stages.get(N.STAGE_TUNE)
    if tune_state is None:
        return None
    return tune_state.result.get("best_per_p")


def _mark_interrupted(ctx: Any, stages: tuple[str, ...]) -> None:
    """An interrupted stage run is KILLED in MLflow (``--resume`` marks it RUNNING again)."""
    _end_running(ctx, stages, "KILLED", "interrupted; continue with --resume")


def _mark_failed(ctx: Any, stages: tuple[str, ...], reason: str) -> None:
    _end_running(ctx, stages, "FAILED", reason)


def _end_running(ctx: Any, stages: tuple[str, ...], status: str, reason: str) -> None:
    from mlflow.tracking import MlflowClient

    from study.state import RUNNING
    from study.tracking import end_stage_run

    for stage in stages:
        run = ctx.state.stages.get(stage)
        if run is not None and run.status == RUNNING:
            try:
                end_stage_run(MlflowClient(ctx.tracking_uri), run.mlflow_run_id, status, error=reason)
            except Exception as exc:  # noqa: BLE001 - the store itself may be what failed
                print(f"warning: could not mark the {stage} stage run {status} in MLflow: {exc}", file=sys.stderr)


def _report(spec: StudySpec, tracking_uri: str) -> None:
    """The threshold analysis (analysis.report) of the study's experiment; its warnings as ``warning:`` lines."""
    import warnings

    from mlflow.exceptions import MlflowException

    from analysis import ThresholdWarning
    from analysis.report import default_out_dir, headline, write_report

    th = spec.threshold
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ThresholdWarning)
            result = write_report(spec.name, tracking_uri, default_out_dir(spec.name),
                                  margins=th.margins if th else None, looks=th.seeds.looks if th else 1,
                                  **({"kl_estimate": th.kl_estimate, "max_seeds": th.seeds.max} if th else {}))
    except ValueError as exc:  # ReportError / ThresholdError: the runs are kept; say why there is no report
        print(f"warning: no threshold report: {exc}", file=sys.stderr)
        return
    except MlflowException as exc:  # the store failed while the report read or logged: the runs are kept
        print(f"warning: no threshold report: MLflow at {tracking_uri}: {exc.message}", file=sys.stderr)
        return
    for w in caught:
        if issubclass(w.category, ThresholdWarning):
            print(f"warning: {w.message}", file=sys.stderr)
    print(f"report: {result.report_path.resolve()}")
    print(f"summary: {result.summary_path.resolve()}")
    for env_id, env in result.analysis.envs.items():
        print(f"  {env_id}: {headline(env)}; stop: {env.stop_reason}")


LOCAL_UI = "http://127.0.0.1:5000"


def _summary(spec: StudySpec, tracking_uri: str, storage: str, seconds: float, experiment_id: str) -> None:
    from study.ui import runs_link, saved_view_link

    print(f"\nstudy '{spec.name}' finished in {seconds / 60:.1f} min")
    print(f"  MLflow: {tracking_uri} (experiment '{spec.name}')")
    print(f"  Tune results, checkpoints and the study state: {storage}/{spec.name}")
    if tracking_uri.startswith("sqlite:///"):
        # One worker and no GenAI job runner: about 0.5 GiB instead of 3 and twice as fast to start (docs/mlflow_ui.md).
        print(f"  look at it: MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false mlflow ui --backend-store-uri {tracking_uri} "
              "--workers 1")
        ui = LOCAL_UI
    else:
        ui = tracking_uri
    if spec.threshold is not None:
        print(f"    the compared arm's seed runs, p = 1 first: {runs_link(ui, experiment_id)}")
        print(f"    the judged values by p and arm (saved view): {saved_view_link(ui, experiment_id)}")
        if spec.threshold.control_ps:
            print(f"    the control arms beside p = 1 (saved view): {saved_view_link(ui, experiment_id, controls=True)}")
    else:
        print(f"    the experiment: {ui}/#/experiments/{experiment_id}/runs")


def exit_now(code: int) -> None:
    """End the process with ``code`` once the atexit handlers (logging's flush among them) have run and
    stdout and stderr are flushed, without the interpreter's teardown of every loaded module: with torch,
    Ray, MLflow and matplotlib loaded that teardown alone is 1-2 s of every study's exit, and nothing of
    the study is in it (the stages closed their files, MLflow committed its writes, Ray is shut down)."""
    import atexit

    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    exit_now(main())
