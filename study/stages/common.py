"""What both stages share: the study's ``Context``, the plan check of ``--resume``, one Tune run
(``_fit``), the stage's state and MLflow stage run, and reading a Tune run's results.

A stage (``study.stages.tune``, ``study.stages.threshold``) opens or continues its stage run
(``_stage_run``), adds a Tune run to it (``_new_wave``), runs that with ``_fit`` and records its end
(``_finish``).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from records import names as N
from study.spec import StudySpec
from study.state import FAILED, FINISHED, RUNNING, StageState, StudyState, Wave, fingerprint, study_folder
from trainables.trial_config import p_key, updates_per_report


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
    extend: bool = False
    """``--extend``: a resumed threshold stage may take a grown seed plan (:func:`extension_problem`)."""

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


def cell_name(cell: Mapping[str, Any]) -> str:
    """``p=0.75`` or ``p=0.75 steps_matched``: a grid cell of the threshold stage as text."""
    text = f"p={p_key(cell['subsample_fraction'])}"
    return text + (f" {cell['method']}" if cell.get("method") else "")


def trial_cell(config: Mapping[str, Any]) -> str:
    """The cell a threshold trial runs (its params' ``cell``), as text; for other trials their p."""
    return cell_name(config.get("cell") or {"subsample_fraction": config.get("subsample_fraction", 1.0)})


EXTENDABLE_KEYS: tuple[str, ...] = ("seeds", "budget", "settle")
"""Keys of the threshold plan that ``--extend`` may change: how many seeds the waves may add (and where),
never what a trial runs."""


def extension_problem(old: Mapping[str, Any], new: Mapping[str, Any]) -> str | None:
    """Why the threshold plan ``new`` is not an extension of ``old`` (None: it is): everything a trial runs
    (configs, grid, arms, settings, budget per seed, seeds per trial) must be the same, the first wave and a
    fixed seed list too; the seed maximum may only grow."""
    from study.state import plan_diff

    def kept(plan: Mapping[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in plan.items() if k not in EXTENDABLE_KEYS}

    if kept(old) != kept(new):
        return "what its trials run changed: " + "; ".join(plan_diff(kept(old), kept(new)))
    (i0, _, m0, f0), (i1, _, m1, f1) = old.get("seeds", [0, 0, 0, []]), new.get("seeds", [0, 0, 0, []])
    if f0 or f1:
        return "a fixed seed list cannot be extended (give waves: seeds {initial, step, max})"
    if i1 != i0:
        return f"the first wave's seeds changed ({i0} -> {i1}); an extension keeps the waves that ran"
    if m1 < m0:
        return f"the seed maximum went down ({m0} -> {m1}); an extension only adds seeds"
    return None


def check_resumable(ctx: Context, stage: str, plan: dict[str, Any]) -> None:
    """Raise PlanChanged when --resume meets a stage that started with another plan (with --extend: a
    threshold plan that is not an extension of it)."""
    from study.state import plan_diff

    previous = ctx.state.stages.get(stage)
    if not ctx.resume or previous is None or previous.fingerprint == fingerprint(plan):
        return
    problem = extension_problem(previous.plan, plan) if stage == N.STAGE_THRESHOLD else "not a threshold stage"
    if ctx.extend and problem is None:
        return
    lines = "\n  ".join(plan_diff(previous.plan, plan))
    if ctx.extend:
        raise PlanChanged(f"the {stage} stage of study '{ctx.spec.name}' cannot be extended ({problem}); what "
                          f"changed:\n  {lines}")
    hint = ("\nOnly the seed plan changed: add --extend to keep every wave that ran and add the new plan's "
            "waves." if problem is None else "")
    raise PlanChanged(
        f"the {stage} stage of study '{ctx.spec.name}' started with another plan (fingerprint "
        f"{previous.fingerprint}, now {fingerprint(plan)}); what changed:\n  {lines}\n"
        f"--resume continues only the study as it was planned. To run the changed study, start it "
        f"under a new name (--name NEW_NAME), or run without --resume to start the {stage} stage afresh "
        f"(the old runs stay in MLflow).{hint}")


# -- one Tune run ---------------------------------------------------------------------------------------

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
        if previous.fingerprint != fingerprint(plan):  # an extension (check_resumable let it through)
            record_extension(client, previous, plan)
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
        **{k: v for k, v in (("env_kwargs", ctx.spec.env_kwargs), ("env_module", ctx.spec.env_module)) if v},
        "fingerprint": fingerprint(plan), **params})
    state = StageState(status=RUNNING, fingerprint=fingerprint(plan), plan=plan, mlflow_run_id=run_id)
    ctx.state.stages[stage] = state
    ctx.save_state()
    return state


def record_extension(client: Any, state: StageState, plan: dict[str, Any]) -> None:
    """Take an extended seed plan into the stage's state and its MLflow stage run (tag
    ``names.TAG_EXTENSIONS``: the params keep the starting plan, the analysis reads the last entry)."""
    import json

    from study.spec import SeedPlan

    initial, step, most = plan["seeds"][:3]
    looks = SeedPlan(initial, step, most).looks
    entries = json.loads(client.get_run(state.mlflow_run_id).data.tags.get(N.TAG_EXTENSIONS) or "[]")
    entries.append({"after_wave": len(state.waves), "seeds": [initial, step, most], "max_seeds": most,
                    "looks": looks, "fingerprint": fingerprint(plan)})
    client.set_tag(state.mlflow_run_id, N.TAG_EXTENSIONS, json.dumps(entries))
    print(f"[threshold] extended after {len(state.waves)} wave(s): seeds up to {most} per p ({looks} looks); "
          "the waves that ran are kept")
    state.plan, state.fingerprint = plan, fingerprint(plan)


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


# -- seeds and failures -----------------------------------------------------------------------------

def seed_groups(seeds: Sequence[int], size: int) -> list[list[int]]:
    """Seeds in trials of ``size`` (the last may be smaller)."""
    return [list(seeds[i:i + size]) for i in range(0, len(seeds), size)]


def _print_failures(stage: str, failed: Sequence[str]) -> None:
    if failed:
        print(f"[{stage}] {len(failed)} trial(s) failed for good (after their retries) and are left out:",
              *failed, sep="\n  ")
