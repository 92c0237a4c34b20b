"""The two stages of a study on Ray Tune: what each runs, how it resumes, what it leaves behind.

- **tune**: ASHA (time attribute env_steps) stops weak configurations while seeded Optuna TPE proposes
  them (``study.search``); every trial trains ``seeds_per_trial`` seeds and is ranked by their mean
  eval_return (``score``: -inf once a seed diverges). It leaves the best settings per p in the state
  file and ``best_config.json``, and the Optuna study for optuna-dashboard.
- **threshold**: every p of the grid with the same settings (module ``study.spec``: ``settings``), in
  trials of ``seeds_per_trial`` seeds, full budget, no early stopping; seeds come in waves where the
  answer is still open. Then the threshold report.

Each Tune run (the tune stage, each threshold wave) has its own folder under the study's folder in the
Tune storage, recorded in the study state file (``study.state``) with the stage's fingerprint; resuming
reads that file. A trial whose process dies is retried from its last checkpoint (``max_failures``
times); one that still fails is marked failed, named, and left out; the stage is then "failed" and
``--resume`` retries it.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from records import names as N
from study.preflight import is_uri
from study.spec import THRESHOLD_ARMS, StudySpec, TuneStageSpec, steps_text
from study.state import FAILED, FINISHED, RUNNING, StageState, StudyState, Wave, fingerprint, study_folder
from trainables.trial_config import p_key, resolve_config, updates_per_report

MAX_CHECKPOINTS_PER_TRIAL = 20
"""A trial saves its state about this many times over its budget (and at the end)."""


class StudyInterrupted(Exception):
    """A stage stopped before all its trials ended (Ctrl-C); its state is saved for --resume."""


class PlanChanged(Exception):
    """--resume of a stage whose resolved plan differs from the one it started with."""


@dataclass
class StageOutcome:
    """What a stage run left: failed trials (after retries), notes for the summary."""

    failed: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    result: dict[str, Any] = field(default_factory=dict)


@dataclass
class Context:
    """What every stage needs: the spec, where things go, and the study's state."""

    spec: StudySpec
    storage: str
    """Tune storage root (local absolute path or URI)."""
    tracking_uri: str
    experiment_id: str
    state: StudyState
    resume: bool
    record: dict[str, str] = field(default_factory=dict)
    """Reproducibility tags of every trial run (versions, git commit)."""
    command: Callable[[Any, str | None], str] | None = None
    """The standalone command of one seed's config."""
    report_dir: Path = Path("reports")

    @property
    def folder(self) -> str:
        return study_folder(self.storage, self.spec.name)

    def save_state(self) -> None:
        """The state file on the Tune storage, and each changed stage's state mirrored to its MLflow stage
        run (artifact ``study_state/<stage>.json``): what ``--resume`` without the storage and an archive
        read."""
        self.state.save(self.storage)
        from study.tracking import mirror_stage_state

        for stage, stage_state in self.state.stages.items():
            mirror_stage_state(self.tracking_uri, stage, stage_state, self._mirrored)

    _mirrored: dict[str, str] = field(default_factory=dict, repr=False)


# -- plans (fingerprinted) ----------------------------------------------------------------------------

def checkpoint_every(budget_steps: int, rollout_steps: int, report_every_steps: int = 0) -> int:
    """Tune iterations between two checkpoints of a trial with this budget and report interval."""
    steps_per_iteration = updates_per_report(report_every_steps, rollout_steps) * rollout_steps
    return max(1, math.ceil(budget_steps / steps_per_iteration / MAX_CHECKPOINTS_PER_TRIAL))


def stage_intervals(spec: StudySpec, budget_steps: int) -> tuple[int, int]:
    """(the trainable's report_every_steps, Tune iterations between checkpoints) of a stage."""
    report_steps = spec.report_steps(budget_steps)
    return report_steps, checkpoint_every(budget_steps, spec.rollout_steps(), report_steps)


def tune_seeds(spec: StudySpec) -> list[int]:
    """The seeds every tune trial trains."""
    assert spec.tune is not None
    return list(range(spec.tune.seed, spec.tune.seed + spec.seeds_per_trial))


def tune_plan(spec: StudySpec) -> dict[str, Any]:
    """Everything that decides what the tune stage's trials run (its fingerprint's input)."""
    t = spec.tune
    assert t is not None
    return {"stage": N.STAGE_TUNE, "base_config": spec.base_config().to_dict(),
            "space": {k: [d.kind, list(d.values)] for k, d in t.space.items()},
            "num_samples": t.num_samples, "budget_steps": t.budget_steps, "seeds": tune_seeds(spec),
            "scheduler": [t.scheduler, t.grace, t.reduction_factor], "search": [t.search, t.search_seed],
            "report_every_steps": spec.report_steps(t.budget_steps)}


def threshold_params(spec: StudySpec, choice: Mapping[str, Mapping[str, Any]] | None) -> dict[str, Any]:
    """The trial params every threshold trial shares: the settings rule for p (``settings``)."""
    th = spec.threshold
    assert th is not None
    choice = dict(choice or {})
    if th.settings == "baseline":
        settings = {"settings_p": 1.0, "per_p": {"1": dict(choice.get("1", {}))}}
    elif th.settings == "per_p":
        settings = {"per_p": {k: dict(v) for k, v in choice.items()}}
    else:  # paper_table: the preset's column of each p
        settings = {"per_p": {}}
    return {**spec.base_params(), "total_steps": th.budget_steps,
            "report_every_steps": spec.report_steps(th.budget_steps), **settings}


def threshold_plan(spec: StudySpec, choice: Mapping[str, Mapping[str, Any]] | None) -> dict[str, Any]:
    """Everything that decides what the threshold stage's trials run (its fingerprint's input).

    The seeds *plan* is in it (initial, step, max), not the seeds the waves have added so far."""
    th = spec.threshold
    assert th is not None
    params = threshold_params(spec, choice)
    configs = {}
    for cell in th.cells(th.p_grid):
        config = resolve_config({**params, "cell": cell}).to_dict()
        config.pop("seed")
        configs[cell_name(cell)] = config
    return {"stage": N.STAGE_THRESHOLD, "p_grid": list(th.p_grid), "budget_steps": th.budget_steps,
            "seeds": [th.seeds.initial, th.seeds.step, th.seeds.max, list(th.seeds.fixed)],
            "settings": th.settings, "arms": list(th.arms), "seeds_per_trial": spec.seeds_per_trial,
            "configs": configs}


def cell_name(cell: Mapping[str, Any]) -> str:
    """``p=0.75`` or ``p=0.75 steps_matched``: a grid cell of the threshold stage as text."""
    text = f"p={p_key(cell['subsample_fraction'])}"
    return text + (f" {cell['method']}" if cell.get("method") else "")


def trial_cell(config: Mapping[str, Any]) -> str:
    """The cell a threshold trial runs (its params' ``cell``), as text; for other trials their p."""
    return cell_name(config.get("cell") or {"subsample_fraction": config.get("subsample_fraction", 1.0)})


def check_resumable(ctx: Context, stage: str, plan: dict[str, Any]) -> None:
    """Raise PlanChanged when --resume meets a stage that started with another plan."""
    from study.state import plan_diff

    previous = ctx.state.stages.get(stage)
    if not ctx.resume or previous is None or previous.fingerprint == fingerprint(plan):
        return
    lines = "\n  ".join(plan_diff(previous.plan, plan))
    raise PlanChanged(
        f"the {stage} stage of study '{ctx.spec.name}' started with another plan (fingerprint "
        f"{previous.fingerprint}, now {fingerprint(plan)}); what changed:\n  {lines}\n"
        f"--resume continues only the study as it was planned. To run the changed study, start it "
        f"under a new name (--name NEW_NAME), or run without --resume to start the {stage} stage afresh "
        "(the old runs stay in MLflow).")


# -- one Tune run ---------------------------------------------------------------------------------------

def _tune_domain(domain: Any) -> Any:
    from ray import tune

    kind, values = domain.kind, list(domain.values)
    if kind == "choice":
        return tune.choice(values)
    if kind == "uniform":
        return tune.uniform(values[0], values[1])
    if kind == "loguniform":
        return tune.loguniform(values[0], values[1])
    return tune.randint(values[0], values[1] + 1)  # inclusive upper bound in the file


def _trial_ended(result: Any) -> bool:
    """Tune marks the last result of every ended trial with done=True, whether it completed or its
    scheduler stopped it; a trial cut short by an interruption lacks it."""
    return result.error is not None or bool((result.metrics or {}).get("done"))


def _fit(ctx: Context, stage: str, run: StageState, wave: Wave, param_space: dict[str, Any], tune_config: Any,
         budget: int, trials: int, seed_runs: int, name_keys: Sequence[str], describe: Callable[[Any], str],
         before_restore: Callable[[], Sequence[str]] | None = None) -> Any:
    """Run (or continue) one Tune run of a stage (``trials`` trials of ``seed_runs`` seeds in all);
    returns its ResultGrid. ``before_restore``: run before Tune restores a killed run (the tune stage
    reconciles its Optuna study with Tune's saved state there); its lines are printed.

    Raises StudyInterrupted when it stopped before all its trials ended.
    """
    import ray
    from ray import tune
    from ray.tune.logger import JsonLoggerCallback

    from study.progress import StageProgress
    from study.callbacks import CheckpointPruner, MlflowTrialLogger
    from study.tracking import reconcile
    from trainables.tune_trainable import PPOTrainable

    spec = ctx.spec
    report_steps, every = stage_intervals(spec, budget)
    trainable = tune.with_resources(PPOTrainable, {"cpu": spec.cpus_per_trial})
    # With a searcher Tune keeps one trial pending at a time by default, which starts trials one by one;
    # allow as many pending trials as can run at once.
    slots = max(1, int(ray.cluster_resources().get("CPU", 1)) // spec.cpus_per_trial)
    os.environ.setdefault("TUNE_MAX_PENDING_TRIALS_PG", str(slots))
    if ctx.resume and tune.Tuner.can_restore(wave.path):
        print(f"[{stage}] resuming from {wave.path}")
        print(f"[{stage}] (if Ray warns 'Failed to fetch metrics' for some trials, those had not reported a "
              "result before the stop; they start from the beginning now)")
        for note in (before_restore() if before_restore is not None else ()):
            print(f"[{stage}] {note}")
        tuner = tune.Tuner.restore(wave.path, trainable=trainable, resume_unfinished=True,
                                   resume_errored=True)
    else:
        logger = MlflowTrialLogger(ctx.tracking_uri, ctx.experiment_id, run.mlflow_run_id, stage, name_keys,
                                   record=ctx.record, command=ctx.command)
        rollout = spec.rollout_steps()
        trained = math.ceil(budget / rollout) * rollout  # a trial trains whole rollouts
        progress = StageProgress(stage, trials, seed_runs * trained, describe)
        folder, name = wave.path.rsplit("/", 1)
        run_config = tune.RunConfig(
            name=name, storage_path=folder, verbose=0,
            callbacks=[logger, progress, JsonLoggerCallback(), CheckpointPruner()],
            failure_config=tune.FailureConfig(max_failures=spec.max_failures),
            # num_to_keep=None: CheckpointPruner deletes old checkpoints once no saved state names them
            checkpoint_config=tune.CheckpointConfig(checkpoint_frequency=every, checkpoint_at_end=True,
                                                    num_to_keep=None),
        )
        tuner = tune.Tuner(trainable, param_space={**param_space, "report_every_steps": report_steps},
                           tune_config=tune_config, run_config=run_config)
    results = tuner.fit()
    notes = reconcile(ctx.tracking_uri, ctx.experiment_id, run.mlflow_run_id, results)
    for note in notes:
        print(f"[{stage}] {note}")
    ended = sum(1 for r in results if _trial_ended(r))
    if ended < trials:
        raise StudyInterrupted(f"stage {stage}: {ended} of {trials} trials ended")
    return results


def result_configs(results: Any) -> list[tuple[Any, dict[str, Any]]]:
    """(result, its trial's config) for every result of a ResultGrid.

    A result's own ``config`` comes from its last report, so a trial that failed before its first report
    (e.g. its environment could not be built) has none; its Trial object (the grid's experiment
    analysis, by trial id = the trial's folder name) still has it.
    """
    # Private: Ray 2.60's ResultGrid has no public way to a trial's config besides the result's own; read
    # defensively, so a Ray without the attribute only loses the config of trials that never reported.
    analysis = getattr(results, "_experiment_analysis", None)
    by_id = {t.trial_id: dict(t.config) for t in getattr(analysis, "trials", None) or []}
    return [(r, r.config or by_id.get(Path(r.path).name, {})) for r in results]


def failed_trials(results: Any) -> list[str]:
    """"<trial id> (p=<p>, seeds <s>): <last line of its error>" for every trial that failed for good."""
    out = []
    for r, config in result_configs(results):
        if r.error is None:
            continue
        reason = str(r.error).strip().splitlines()[-1] if str(r.error).strip() else type(r.error).__name__
        trial_id = (r.metrics or {}).get("trial_id") or Path(r.path).name
        out.append(f"{trial_id} ({trial_cell(config)}, seeds {config.get('seeds') or config.get('seed')}): {reason}")
    return out


def _stage_run(ctx: Context, stage: str, plan: dict[str, Any], params: Mapping[str, Any]) -> StageState:
    """The stage's state: the one to continue (--resume), else a new one with a new MLflow stage run."""
    from mlflow.tracking import MlflowClient

    from study.tracking import end_stage_run, new_stage_run, reopen_run

    client = MlflowClient(ctx.tracking_uri)
    previous = ctx.state.stages.get(stage)
    if ctx.resume and previous is not None:
        reopen_run(client, previous.mlflow_run_id)
        # The state says what MLflow says: RUNNING, so an interrupt or an error from here on ends the
        # MLflow run (run.py ends the stage runs whose state is RUNNING).
        previous.status = RUNNING
        ctx.save_state()
        return previous
    if ctx.resume:
        print(f"[{stage}] nothing to resume; starting the stage")
    if previous is not None and previous.status == RUNNING:
        # An unfinished run that will not be continued: say so in MLflow instead of leaving it RUNNING.
        end_stage_run(client, previous.mlflow_run_id, "KILLED", error="superseded by a new run of the stage")
    run_id = new_stage_run(client, ctx.experiment_id, stage, {
        "study_file": str(ctx.spec.path), "env_id": ctx.spec.env_id, "preset": ctx.spec.preset,
        "fingerprint": fingerprint(plan), **params})
    state = StageState(status=RUNNING, fingerprint=fingerprint(plan), plan=plan, mlflow_run_id=run_id)
    ctx.state.stages[stage] = state
    ctx.save_state()
    return state


def _new_wave(ctx: Context, stage: str, run: StageState, trials: list[dict[str, Any]]) -> Wave:
    suffix = f"-wave{len(run.waves) + 1}" if stage == N.STAGE_THRESHOLD else ""
    wave = Wave(path=f"{ctx.folder}/{stage}-{time.strftime('%Y%m%d-%H%M%S')}{suffix}", trials=trials)
    run.waves.append(wave)
    ctx.save_state()
    return wave


def _finish(ctx: Context, stage: str, run: StageState, failed: list[str], metrics: Mapping[str, float],
            started: float) -> None:
    """Record the end of a stage: state file, MLflow stage run (summary metrics; FAILED if trials failed)."""
    from mlflow.tracking import MlflowClient

    from study.tracking import end_stage_run

    run.failed_trials = failed
    run.status = FAILED if failed else FINISHED
    ctx.save_state()
    summary = {"wall_time_s": time.monotonic() - started, "failed_trials": len(failed), **metrics}
    end_stage_run(MlflowClient(ctx.tracking_uri), run.mlflow_run_id, "FAILED" if failed else "FINISHED",
                  summary, error=("; ".join(failed)[:5000] if failed else None))


def _seed_summary(results: Any) -> dict[str, float]:
    """Stage metrics from a ResultGrid: trials, seed runs, env steps, best seed-mean eval_return, diverged."""
    trials = seed_runs = diverged = 0
    steps, best = 0.0, -math.inf
    for r, config in result_configs(results):
        trials += 1
        metrics = r.metrics or {}
        seeds = len(config.get("seeds") or [config.get("seed", 0)])
        seed_runs += seeds
        steps += float(metrics.get("env_steps", 0.0)) * seeds
        diverged += len(metrics.get("divergence") or {})
        score = metrics.get("eval_return")
        if score is not None and math.isfinite(score):
            best = max(best, float(score))
    return {"trials": trials, "seed_runs": seed_runs, "env_steps": steps, "diverged_seeds": diverged,
            **({"best_eval_return": best} if math.isfinite(best) else {})}


# -- the tune stage -------------------------------------------------------------------------------------

COST_KEYS: tuple[str, ...] = ("d_model", "update_epochs")
"""The swept keys that drive a trial's cost: the networks' width (acting and update, squared) and the
update's epochs."""


def config_cost(config: Mapping[str, Any]) -> float:
    """A trial's relative cost per env step from its width and epochs: (update_epochs + 1) x d_model^2
    (one forward pass to act, the update's epochs); 1 for a config that sets neither."""
    width = float(config.get("d_model") or 1)
    return (float(config.get("update_epochs") or 0) + 1) * width * width


def costly_first(configs: Sequence[Mapping[str, Any]], base: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The configurations of an enumerated tune space in the order Tune should start them: costliest
    first (:func:`config_cost`, a key the configuration does not sweep taken from ``base``), the file's
    order among equals. The stage's last trials are then its cheapest, so the core whose trial ends first
    idles least while the last one finishes (the longest-first rule)."""
    return sorted((dict(c) for c in configs), key=lambda c: -config_cost({**base, **c}))


def best_per_p(results: Any, keys: Sequence[str]) -> dict[str, dict[str, Any]]:
    """For each p tried, the trial that got furthest (env steps), then scored best (seed mean), then, at a
    tie (several configurations at CartPole's cap of 500), the cheapest (:func:`config_cost`), whatever
    order they ran in."""
    best: dict[str, tuple[tuple[float, float, float], dict[str, Any]]] = {}
    for result in results:
        if result.metrics is None or result.config is None:
            continue
        p = p_key(result.config.get("subsample_fraction", 1.0))
        score = result.metrics.get("score")
        rank = (float(result.metrics.get("env_steps", 0)),
                -math.inf if score is None or math.isnan(score) else float(score), -config_cost(result.config))
        if p not in best or rank > best[p][0]:
            best[p] = (rank, {"settings": {k: result.config[k] for k in keys if k in result.config},
                              "score": rank[1], "env_steps": rank[0],
                              "trial_id": result.metrics.get("trial_id")})
    return {k: v[1] for k, v in sorted(best.items(), key=lambda kv: -float(kv[0]))}


def _optuna_storage(ctx: Context) -> Any:
    """The tune stage's persisted Optuna storage (sqlite in the study folder), or None for a URI storage."""
    if is_uri(ctx.storage):
        return None
    import optuna

    Path(ctx.folder).mkdir(parents=True, exist_ok=True)
    return optuna.storages.RDBStorage(f"sqlite:///{Path(ctx.folder) / 'optuna.db'}")


def enumerates(t: TuneStageSpec) -> bool:
    """True when the tune stage runs its space as a grid, each configuration once: every domain is a
    choice and the space has no more configurations than ``num_samples``."""
    return all(d.kind == "choice" for d in t.space.values()) and t.space_size <= t.num_samples


def tune_trials(t: TuneStageSpec) -> int:
    """Trials the tune stage runs: the space's size when it is enumerated (:func:`enumerates`), else
    ``num_samples``."""
    return int(t.space_size) if enumerates(t) else t.num_samples


def random_search(seed: int) -> Any:
    """Tune's random search, seeded so that a study proposes the same configurations every time."""
    from ray.tune.search.basic_variant import BasicVariantGenerator

    return BasicVariantGenerator(random_state=seed)


def run_tune(ctx: Context) -> dict[str, dict[str, Any]]:
    """Run (or continue) the tune stage; returns the best settings per p (``{"<p>": {key: value}}``)."""
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler, FIFOScheduler
    from ray.tune.search.optuna import OptunaSearch

    from study.search import DistinctConfigs, config_key

    spec, t = ctx.spec, ctx.spec.tune
    assert t is not None
    plan = tune_plan(spec)
    run = _stage_run(ctx, N.STAGE_TUNE, plan, {"trials": t.num_samples, "budget_steps": t.budget_steps,
                                               "seeds_per_trial": spec.seeds_per_trial})
    started = time.monotonic()
    keys = tuple(t.space)
    wave = run.waves[-1] if (ctx.resume and run.waves) else _new_wave(ctx, N.STAGE_TUNE, run, [])
    run.result["optuna_study"] = f"{spec.name}-{wave.path.rsplit('/', 1)[-1]}"
    enumerate_space = enumerates(t)
    # A stage recovered from MLflow (no Tune storage): its trials that MLflow holds complete count; the
    # remaining ones run in a new Tune run, with Optuna's history rebuilt from the complete ones.
    fresh_rerun = ctx.resume and wave.recovered and not tune.Tuner.can_restore(wave.path)
    prior = recovered_tune_trials(ctx, run, delete_incomplete=fresh_rerun) if wave.recovered else []
    if fresh_rerun:
        run.result["rerun_trials"] = max(0, tune_trials(t) - len(prior))
        print(f"[tune] recovered from MLflow: {len(prior)} complete trial(s) count; "
              f"{run.result['rerun_trials']} run now")
    prior_keys = {config_key(r.config, keys): r.metrics["score"] for r in prior}
    if enumerate_space:
        from ray.tune.search.basic_variant import BasicVariantGenerator

        # Each configuration once (those MLflow already holds complete excepted), costliest first.
        space = {k: tune.choice(list(d.values)) for k, d in t.space.items()}
        remaining = costly_first([dict(zip(t.space, values))
                                  for values in itertools.product(*(d.values for d in t.space.values()))
                                  if config_key(dict(zip(t.space, values)), keys) not in prior_keys],
                                 spec.base_config().to_dict())
        search_alg = BasicVariantGenerator(points_to_evaluate=remaining, random_state=t.search_seed)
        samples = trials = len(remaining)
        if not wave.recovered:
            print(f"[tune] the space has {trials} configurations (<= num_samples={t.num_samples}): each runs "
                  "once, the costliest first")
    else:
        space = {k: _tune_domain(d) for k, d in t.space.items()}
        if t.search == "optuna":
            # Optuna's TPE, seeded (its first proposals are seeded random draws, then TPE); persisted so
            # that optuna-dashboard and optuna.visualization can open it. Recovered trials are told first.
            told = [r for r in prior if math.isfinite(r.metrics["score"])]
            searcher = OptunaSearch(seed=t.search_seed, storage=_optuna_storage(ctx),
                                    study_name=run.result["optuna_study"],
                                    points_to_evaluate=[{k: r.config[k] for k in keys} for r in told] or None,
                                    evaluated_rewards=[r.metrics["score"] for r in told] or None)
            search_alg = DistinctConfigs(searcher, keys)
            search_alg.seen.update({key: "recovered" for key in prior_keys})
            search_alg.scores.update({key: v for key, v in prior_keys.items() if math.isfinite(v)})
        else:
            search_alg = random_search(t.search_seed)
        samples = trials = t.num_samples
    if wave.recovered:
        samples = trials = int(run.result.get("rerun_trials", trials))
    param_space = {**spec.base_params(), "total_steps": t.budget_steps, "seeds": tune_seeds(spec),
                   "stop_on_divergence": True, **space}
    scheduler = (ASHAScheduler(time_attr="env_steps", max_t=t.budget_steps, grace_period=t.grace,
                               reduction_factor=t.reduction_factor)
                 if t.scheduler == "asha" else FIFOScheduler())
    tune_config = tune.TuneConfig(metric="score", mode="max", scheduler=scheduler, search_alg=search_alg,
                                  num_samples=samples, reuse_actors=True,
                                  max_concurrent_trials=spec.max_concurrent or None,
                                  trial_dirname_creator=lambda trial: trial.trial_id)

    def describe(trial: Any) -> str:
        return ", ".join(f"{k}={trial.config.get(k)}" for k in keys)

    def before_restore() -> list[str]:
        from study.search import reconcile_with_tune

        if enumerate_space or t.search != "optuna":
            return []
        return reconcile_with_tune(wave.path, _optuna_storage(ctx), run.result["optuna_study"], "score")

    results = (_fit(ctx, N.STAGE_TUNE, run, wave, param_space, tune_config, t.budget_steps, trials,
                    trials * spec.seeds_per_trial, keys, describe, before_restore) if samples else [])
    if prior:
        ran = {(r.metrics or {}).get("trial_id") or Path(r.path).name for r in results}
        results = [*results, *(r for r in prior if r.metrics["trial_id"] not in ran)]
    failed = failed_trials(results)
    wave.status = FAILED if failed else FINISHED
    if t.scheduler == "asha":
        stopped = sum(1 for r in results if r.metrics and r.metrics.get("env_steps", 0) < t.budget_steps)
        print(f"[tune] ASHA stopped {stopped} of {len(results)} trials before {steps_text(t.budget_steps)} steps")
    swept = tuple(k for k in keys if k != "subsample_fraction")
    best = best_per_p(results, swept)
    chosen = {p: b["settings"] for p, b in best.items()}
    run.result["best_per_p"] = chosen
    _finish(ctx, N.STAGE_TUNE, run, failed, _seed_summary(results), started)
    write_best_config(ctx, best, t.space_size if enumerate_space else None)
    print("\nbest settings per p (tune stage; score = seed-mean eval_return):")
    print(f"  {'p':>5}  {'score':>9}  {'env_steps':>9}  settings")
    for p, b in best.items():
        print(f"  {p:>5}  {b['score']:9.2f}  {steps_text(b['env_steps']):>9}  {b['settings']}")
    _print_failures(N.STAGE_TUNE, failed)
    return chosen


def write_best_config(ctx: Context, best: Mapping[str, Mapping[str, Any]], enumerated: float | None) -> Path:
    """``reports/<study>/best_config.json``: best settings per p, seed-mean score, a search-space snippet;
    with Optuna, its importance and history plots beside it. All logged to the tune stage run."""
    from mlflow.tracking import MlflowClient

    out = ctx.report_dir / ctx.spec.name
    out.mkdir(parents=True, exist_ok=True)
    # JSON has no -Infinity: an unscored or diverged trial's score is null (strict JSON readers, jq).
    best = {p: {**b, "score": round(float(b["score"]), 6) if math.isfinite(float(b["score"])) else None}
            for p, b in best.items()}
    top = max(best.items(), key=lambda kv: -math.inf if kv[1]["score"] is None else kv[1]["score"], default=None)
    snippet = None
    if "1" in best:
        base = {**ctx.spec.base, **best["1"]["settings"]}
        snippet = "STUDY = " + repr({"name": f"{ctx.spec.name}-best", "env_id": ctx.spec.env_id,
                                     "preset": ctx.spec.preset, "base": base, "threshold": {}})
    document = {"study": ctx.spec.name, "env_id": ctx.spec.env_id,
                "score": "seed-mean eval_return of the trial's seeds at its last report",
                "per_p": dict(best), "best": {"p": top[0], **top[1]} if top else None,
                "search_space_snippet": snippet}
    path = out / "best_config.json"
    path.write_text(json.dumps(document, indent=1, default=str, allow_nan=False) + "\n")
    files = [path]
    if ctx.spec.tune is not None and ctx.spec.tune.search == "optuna" and not enumerated:
        files += optuna_plots(ctx, out)
    client = MlflowClient(ctx.tracking_uri)
    run_id = ctx.state.stages[N.STAGE_TUNE].mlflow_run_id
    for file in files:
        client.log_artifact(run_id, str(file))
    print(f"[tune] best settings: {path.resolve()}")
    return path


def optuna_plots(ctx: Context, out: Path) -> list[Path]:
    """Optimisation history and hyperparameter importance of the persisted Optuna study, as PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from optuna.visualization import matplotlib as ovm

    storage = _optuna_storage(ctx)
    if storage is None:
        return []
    name = ctx.state.stages[N.STAGE_TUNE].result.get("optuna_study", "")
    try:
        study = optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        return []
    paths = []
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    plots = [("optuna_history.png", ovm.plot_optimization_history)]
    if len(complete) >= 2 and len({tuple(sorted(t.params.items())) for t in complete}) >= 2:
        plots.append(("optuna_importance.png", ovm.plot_param_importances))
    for file, plot in plots:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # optuna marks its matplotlib plots experimental
                ax = plot(study)
        except (ValueError, RuntimeError) as exc:  # too few finished trials for this plot
            print(f"[tune] no {file}: {exc}")
            continue
        figure = ax.figure if hasattr(ax, "figure") else ax[0].figure
        figure.tight_layout()
        figure.savefig(out / file, dpi=100)
        plt.close(figure)
        paths.append(out / file)
    return paths


# -- the threshold stage --------------------------------------------------------------------------------

def seed_groups(seeds: Sequence[int], size: int) -> list[list[int]]:
    """Seeds in trials of ``size`` (the last may be smaller)."""
    return [list(seeds[i:i + size]) for i in range(0, len(seeds), size)]


def open_p_after_waves(ctx: Context, stage_run_id: str, k: int = 1) -> list[float] | None:
    """The p values whose verdict can still change p*, from an analysis of the stage's runs so far
    (before wave ``k``, 0-based); None when no analysis is possible (e.g. every p = 1 trial failed for
    good): a warning line says why and the stage adds no more waves (``--resume`` retries the failed
    trials, then goes on).

    The same analysis as the final report (``analysis``, the study's margins), with alpha spent over the
    planned looks (``SeedPlan.looks``) as the report spends it (O'Brien-Fleming at the information
    fraction the baseline's seeds reached), so each look is one of the looks the report's method section
    counts.
    """
    from mlflow.tracking import MlflowClient

    from analysis import analyse, open_p
    from analysis.report import SPENDING
    from analysis.loader import load_threshold_runs
    from analysis.margins import env_facts

    th = ctx.spec.threshold
    assert th is not None
    client = MlflowClient(ctx.tracking_uri)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the final report lists what the analysis warns about
            loaded = load_threshold_runs(client, client.get_experiment(ctx.experiment_id), stage_run_id)
            envs = sorted({key.env_id for key in loaded.runs})
            analysis = analyse(loaded.runs, {e: env_facts(e) for e in envs}, th.margins, looks=th.seeds.looks,
                               kl_estimate=th.kl_estimate, max_seeds=th.seeds.max, spending=SPENDING)
    except ValueError as exc:  # ReportError, ThresholdError, MarginError: the runs so far cannot be analysed
        print(f"[threshold] warning: no analysis before wave {k + 1} ({exc}); no more waves are added")
        return None
    opened: set[float] = set()
    for env_id, env in analysis.envs.items():
        opened.update(open_p(env))
        print(f"[threshold] analysis so far ({env_id}): p* = {env.p_star:g}, stop: {env.stop_reason}")
    return sorted(opened, reverse=True)


def run_threshold(ctx: Context, choice: Mapping[str, Mapping[str, Any]] | None,
                  next_open: Callable[[int], Sequence[float] | None] | None = None) -> StageOutcome:
    """Run (or continue) the threshold stage, wave by wave.

    ``next_open(k)``: the p values that wave ``k`` (0-based, after the first) should add seeds to (empty:
    the answer is settled; None: no analysis was possible, add no wave); default:
    :func:`open_p_after_waves`. A fixed seed list has one wave. A resumed stage skips its finished waves
    and restores the others (a failed wave's errored trials are retried); its summary covers every wave.

    Raises PlanChanged (before anything runs) when --resume meets a stage planned with another choice.
    """
    from ray import tune

    from analysis.loader import AnalysisSettings

    spec, th = ctx.spec, ctx.spec.threshold
    assert th is not None
    plan = threshold_plan(spec, choice)
    params = threshold_params(spec, choice)
    check_resumable(ctx, N.STAGE_THRESHOLD, plan)  # a resumed tune stage may have changed the choice
    used = params.get("per_p") or {}
    print(f"[threshold] settings: {th.settings} "
          + {"baseline": f"(every p runs the p = 1 settings: {used.get('1') or 'the preset'})",
             "paper_table": "(the preset's column of each p)",
             "per_p": f"(each p with the tune stage's best: {used or 'none: the preset'})"}[th.settings])
    run = _stage_run(ctx, N.STAGE_THRESHOLD, plan, {
        "p_grid": list(th.p_grid), "seeds": th.seeds.describe(), "budget_steps": th.budget_steps,
        "settings": th.settings, "arms": list(th.arms), "arm_p_grid": list(th.control_ps),
        "seeds_per_trial": spec.seeds_per_trial,
        **AnalysisSettings(th.margins, looks=th.seeds.looks, kl_estimate=th.kl_estimate,
                           max_seeds=th.seeds.max).to_params()})
    started = time.monotonic()
    session_results: list[Any] = []
    if next_open is None:
        def next_open(k: int) -> Sequence[float] | None:
            return open_p_after_waves(ctx, run.mlflow_run_id, k)
    for k in range(th.seeds.looks):
        if k < len(run.waves) and run.waves[k].status == FINISHED:
            continue  # its summary is in the state file; a failed wave is restored and retried below
        if k < len(run.waves):
            wave = run.waves[k]
            ps = sorted({t["p"] for t in wave.trials}, reverse=True)
            seeds = sorted({s for t in wave.trials for s in t["seeds"]})
        else:
            seeds = list(th.seeds.wave(k))
            opened = list(th.p_grid) if k == 0 else next_open(k)
            if opened is None:  # no analysis was possible (open_p_after_waves said why)
                break
            ps = list(opened)
            if not seeds or not ps:
                print(f"[threshold] wave {k + 1}: no p left open; the answer is settled" if not ps else
                      f"[threshold] wave {k + 1}: no seeds left in the plan")
                break
            groups = seed_groups(seeds, spec.seeds_per_trial)
            wave = _new_wave(ctx, N.STAGE_THRESHOLD, run, [{"p": p, "seeds": g} for p in ps for g in groups])
            if k:
                print(f"[threshold] wave {k + 1}: seeds {seeds[0]}-{seeds[-1]} for p = "
                      + ", ".join(f"{p:g}" for p in ps) + " (their verdicts can still change p*)")
        groups = seed_groups(seeds, spec.seeds_per_trial)
        cells = th.cells(ps)
        # A grid over cells (p, and the control arm at p < 1) crossed with the seed groups.
        param_space = {**params, "cell": tune.grid_search(cells), "seeds": tune.grid_search(groups)}
        tune_config = tune.TuneConfig(num_samples=1, reuse_actors=True,
                                      max_concurrent_trials=spec.max_concurrent or None,
                                      trial_dirname_creator=lambda trial: trial.trial_id)
        trials = len(cells) * len(groups)

        def describe(trial: Any) -> str:
            return f"{trial_cell(trial.config)}, seeds {trial.config['seeds']}"

        if wave.recovered:
            results = _rerun_recovered_wave(ctx, run, k, wave, ps, seeds, params, tune_config, describe)
        else:
            results = _fit(ctx, N.STAGE_THRESHOLD, run, wave, param_space, tune_config, th.budget_steps, trials,
                           len(cells) * len(seeds), ("subsample_fraction", "method"), describe)
        wave.failed = failed_trials(results)
        wave.summary = _seed_summary(results)
        # A wave with a trial that failed for good is not finished: --resume restores it (resume_errored).
        wave.status = FAILED if wave.failed else FINISHED
        ctx.save_state()
        session_results.extend(results)
    failed = [f for w in run.waves for f in w.failed]
    _finish(ctx, N.STAGE_THRESHOLD, run, failed, sum_summaries([w.summary for w in run.waves]), started)
    _print_failures(N.STAGE_THRESHOLD, failed)
    print_final_returns(session_results)
    return StageOutcome(failed=failed)


def _rerun_recovered_wave(ctx: Context, run: StageState, k: int, wave: Wave, ps: Sequence[float],
                          seeds: Sequence[int], params: Mapping[str, Any], tune_config: Any,
                          describe: Callable[[Any], str]) -> list[Any]:
    """A threshold wave recovered from MLflow: Tune runs of only the (cell, seeds) that MLflow does not
    hold complete (``missing_threshold_trials``), one per distinct set of cells, until none is left or a
    trial fails for good. A Tune run of it cut short is restored first (``wave.rerun``)."""
    from ray import tune

    th = ctx.spec.threshold
    assert th is not None
    out: list[Any] = []
    while True:
        if not (wave.rerun and tune.Tuner.can_restore(wave.path)):
            todo = missing_threshold_trials(ctx, run, ps, seeds)
            if not todo:
                return out
            merged: dict[str, dict[str, Any]] = {}
            for job in todo:
                key = json.dumps([cell_name(c) for c in job["cells"]])
                merged.setdefault(key, {"cells": job["cells"], "seeds": []})["seeds"].append(job["seeds"])
            job = next(iter(merged.values()))
            wave.rerun = [{"cells": job["cells"], "seeds": job["seeds"]}]
            wave.path = f"{ctx.folder}/threshold-{time.strftime('%Y%m%d-%H%M%S')}-wave{k + 1}-rerun"
            ctx.save_state()
            print(f"[threshold] wave {k + 1} recovered from MLflow: running "
                  + ", ".join(cell_name(c) for c in job["cells"]) + f" for seeds {job['seeds']} again")
        job = wave.rerun[0]
        cells, groups = job["cells"], job["seeds"]
        param_space = {**params, "cell": tune.grid_search(cells), "seeds": tune.grid_search(groups)}
        results = _fit(ctx, N.STAGE_THRESHOLD, run, wave, param_space, tune_config, th.budget_steps,
                       len(cells) * len(groups), len(cells) * sum(len(g) for g in groups),
                       ("subsample_fraction", "method"), describe)
        out.extend(results)
        wave.rerun = []
        ctx.save_state()
        if failed_trials(results):
            return out  # --resume retries them


def sum_summaries(summaries: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """The stage's seed summary from its waves' (``_seed_summary``): counts summed, the best return the
    largest."""
    total: dict[str, float] = {"trials": 0, "seed_runs": 0, "env_steps": 0.0, "diverged_seeds": 0}
    for summary in summaries:
        for key in total:
            total[key] += summary.get(key, 0)
        if "best_eval_return" in summary:
            total["best_eval_return"] = max(total.get("best_eval_return", -math.inf), summary["best_eval_return"])
    return total


def print_final_returns(results: Sequence[Any]) -> None:
    """Seed-mean final eval_return per cell (p, arm) of the trials this session ran."""
    by_cell: dict[str, list[float]] = {}
    for result in results:
        if result.metrics and result.config:
            value = result.metrics.get("eval_return")
            if value is not None and math.isfinite(value):
                by_cell.setdefault(trial_cell(result.config), []).append(float(value))
    if not by_cell:
        return
    print("\nthreshold stage, final eval_return (mean over trials of their seed means):")
    for cell in sorted(by_cell, key=lambda c: (-float(c.split()[0][2:]), c)):
        values = by_cell[cell]
        print(f"  {cell:<22} {sum(values) / len(values):9.2f}  ({len(values)} trial(s))")


def _print_failures(stage: str, failed: Sequence[str]) -> None:
    if failed:
        print(f"[{stage}] {len(failed)} trial(s) failed for good (after their retries) and are left out:",
              *failed, sep="\n  ")


# -- resuming from MLflow alone (the Tune storage is gone) ------------------------------------------------

def recover_state(ctx: Context) -> list[str]:
    """``--resume`` found no state file on the storage: rebuild the study's state from MLflow, where each
    stage run holds its stage's state (``study_state/<stage>.json``, mirrored at every save), and save it
    on the storage. Returns what it did, as lines.

    Every stage keeps its plan and fingerprint (so an edited study is refused as before), its status,
    its waves and choices (the tune stage's best settings per p); an unfinished wave is marked
    ``recovered``: the seed runs MLflow holds complete count, the others run again from the start.
    """
    import dataclasses

    from mlflow.tracking import MlflowClient

    from records.store import search_all
    from study.tracking import read_stage_state

    client = MlflowClient(ctx.tracking_uri)
    experiment = client.get_experiment_by_name(ctx.spec.name)
    if experiment is None:
        return []
    notes = []
    fields = {f.name for f in dataclasses.fields(StageState)}
    for stage in N.STAGES:
        runs = search_all(client, experiment.experiment_id,
                          f"tags.{N.TAG_ROLE} = '{N.ROLE_STAGE}' and tags.{N.TAG_STAGE} = '{stage}'",
                          order_by=["attributes.start_time DESC"])
        if not runs:
            continue
        run = runs[0]
        data = read_stage_state(client, run.info.run_id, stage)
        if data is None:
            notes.append(f"the {stage} stage run {run.info.run_id} holds no study state (written by an older "
                         "version): the stage starts afresh")
            continue
        if data.get("fingerprint") != run.data.params.get("fingerprint"):
            notes.append(f"the {stage} stage run {run.info.run_id}'s recorded state does not match its fingerprint "
                         "param: the stage starts afresh")
            continue
        waves = []
        wave_fields = {f.name for f in dataclasses.fields(Wave)}
        for raw in data.pop("waves", []):
            wave = Wave(**{k: v for k, v in raw.items() if k in wave_fields})
            wave.path = f"{ctx.folder}/{wave.path.rsplit('/', 1)[-1]}"
            wave.recovered = wave.recovered or wave.status != FINISHED
            waves.append(wave)
        state = StageState(**{k: v for k, v in data.items() if k in fields and k != "waves"}, waves=waves)
        state.mlflow_run_id = run.info.run_id  # an imported store gives the run a new id
        ctx.state.stages[stage] = state
        done = sum(1 for w in waves if w.status == FINISHED)
        notes.append(f"{stage}: stage run {run.info.run_id} ({state.status}, {done} of {len(waves)} Tune run(s) "
                     "finished) recovered from MLflow")
    if ctx.state.stages:
        ctx.save_state()
    return notes


def seed_run_complete(client: Any, run: Any) -> bool:
    """True when a seed run ended as a result (completed, stopped by ASHA, diverged) with every update
    of its history logged once, from the first rollout on."""
    from study.tracking import ENV_STEPS

    status = run.data.tags.get(N.TAG_TRIAL_STATUS)
    if status not in (N.STATUS_COMPLETED, N.STATUS_STOPPED, N.STATUS_DIVERGED):
        return False
    try:
        rollout, total = int(run.data.params["rollout_steps"]), int(run.data.params["total_steps"])
    except (KeyError, ValueError):
        return False
    steps = [int(m.step) for m in client.get_metric_history(run.info.run_id, ENV_STEPS)]
    if not steps or sorted(steps) != list(range(rollout, max(steps) + 1, rollout)):
        return False
    return status != N.STATUS_COMPLETED or max(steps) >= total


def end_if_running(client: Any, run: Any) -> None:
    """End a complete seed run that MLflow still shows RUNNING: the driver was killed between its
    trial_status tag and the end of the run, and nothing else would end it."""
    if run.info.status == "RUNNING":
        diverged = run.data.tags.get(N.TAG_TRIAL_STATUS) == N.STATUS_DIVERGED
        client.set_terminated(run.info.run_id, "FAILED" if diverged else "FINISHED")


def _stage_seed_runs(ctx: Context, stage: str, stage_run_id: str) -> tuple[Any, list[Any]]:
    from mlflow.tracking import MlflowClient

    from records.store import search_all, trial_filter

    client = MlflowClient(ctx.tracking_uri)
    return client, search_all(client, ctx.experiment_id, trial_filter(stage, stage_run_id))


def _run_cell(run: Any) -> str:
    """The cell a threshold seed run belongs to, from its tags: every control arm (``THRESHOLD_ARMS`` but
    subsample) is its own cell, as ``ThresholdSpec.cells`` names it."""
    tags = run.data.tags
    cell = {"subsample_fraction": float(tags.get(N.TAG_P, "1"))}
    method = tags.get(N.TAG_METHOD)
    if method in THRESHOLD_ARMS and method != "subsample":
        cell["method"] = method
    return cell_name(cell)


def missing_threshold_trials(ctx: Context, run: StageState, ps: Sequence[float],
                             seeds: Sequence[int]) -> list[dict[str, Any]]:
    """A recovered threshold wave's trials still to run, ``{"cells": [...], "seeds": [...]}``: per cell
    the seeds without a complete seed run in MLflow, the seed runs of those seeds that are incomplete
    deleted first (MLflow's trash) so that every (cell, seed) keeps one run."""
    th = ctx.spec.threshold
    assert th is not None
    client, runs = _stage_seed_runs(ctx, N.STAGE_THRESHOLD, run.mlflow_run_id)
    cells = {cell_name(c): c for c in th.cells(ps)}
    complete: set[tuple[str, int]] = set()
    for r in runs:
        key = (_run_cell(r), int(r.data.tags.get(N.TAG_SEED, -1)))
        if key[0] not in cells or key[1] not in seeds:
            continue
        if seed_run_complete(client, r) and key not in complete:
            complete.add(key)
            end_if_running(client, r)
        else:
            client.delete_run(r.info.run_id)
    todo: dict[tuple[int, ...], list[dict[str, Any]]] = {}
    for group in seed_groups(list(seeds), ctx.spec.seeds_per_trial):
        for name, cell in cells.items():
            missing = tuple(s for s in group if (name, s) not in complete)
            if missing:
                todo.setdefault(missing, []).append(cell)
    return [{"cells": c, "seeds": list(s)} for s, c in todo.items()]


class RecoveredResult:
    """A tune trial that MLflow holds complete, shaped like the Tune results the stage ranks."""

    def __init__(self, trial_id: str, config: dict[str, Any], env_steps: float, score: float) -> None:
        self.metrics = {"trial_id": trial_id, "env_steps": env_steps, "score": score, "eval_return": score,
                        "done": True, "divergence": {}}
        self.config, self.error, self.path, self.checkpoint = config, None, f"mlflow:{trial_id}", None


def _typed(domain: Any, text: str) -> Any:
    if domain.kind == "choice":
        for value in domain.values:
            if str(value) == text or (isinstance(value, float) and p_key(value) == text):
                return value
        return text
    return int(text) if domain.kind == "randint" else float(text)


def recovered_tune_trials(ctx: Context, run: StageState, delete_incomplete: bool) -> list[RecoveredResult]:
    """The tune trials whose every seed run MLflow holds complete, as results (score: the seeds' mean
    last eval_return, -inf when one diverged); with ``delete_incomplete``, the seed runs of the other
    trials go to MLflow's trash (their trials run again as new trials)."""
    t = ctx.spec.tune
    assert t is not None
    client, runs = _stage_seed_runs(ctx, N.STAGE_TUNE, run.mlflow_run_id)
    by_trial: dict[str, list[Any]] = {}
    for r in runs:
        by_trial.setdefault(r.data.tags.get(N.TAG_TRIAL_ID, ""), []).append(r)
    out = []
    for trial_id, seed_runs in by_trial.items():
        if len(seed_runs) == ctx.spec.seeds_per_trial and all(seed_run_complete(client, r) for r in seed_runs):
            for r in seed_runs:
                end_if_running(client, r)
            params = seed_runs[0].data.params
            config = {**ctx.spec.base_params(), "total_steps": t.budget_steps, "seeds": tune_seeds(ctx.spec),
                      "stop_on_divergence": True, **{k: _typed(d, params[k]) for k, d in t.space.items() if k in params}}
            diverged = any(r.data.tags.get(N.TAG_TRIAL_STATUS) == N.STATUS_DIVERGED for r in seed_runs)
            returns = [r.data.metrics.get("eval_return", -math.inf) for r in seed_runs]
            score = -math.inf if diverged else sum(returns) / len(returns)
            steps = max(r.data.metrics.get("env_steps", 0.0) for r in seed_runs)
            out.append(RecoveredResult(trial_id, config, steps, score))
        elif delete_incomplete:
            for r in seed_runs:
                client.delete_run(r.info.run_id)
    return out
