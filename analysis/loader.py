"""Reading a study's threshold-stage runs and analysis settings (the analysis' only input), from MLflow or
from any other :class:`RunSource` (records.archive reads an archive's tables directly, no store needed).

Threshold trial runs are tagged role=trial, stage=threshold (records.names), one per (env_id,
subsample_fraction, seed); runs of method vanilla/subsample form the compared arm, the control arms
(ARM_METHODS) are read beside it. Runs whose ``trial_status`` is completed or diverged are used; stopped
and failed runs are left out and listed.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field

from mlflow.entities import Experiment, Run
from mlflow.tracking import MlflowClient

from analysis.margins import Margins
from analysis.model import (
    BASELINE_P, DEFAULT_ALPHA, DEFAULT_KL_ESTIMATE, KL_ESTIMATES, History, RunKey, SeedRun,
)
from records import names, store
from records.source import MlflowRunSource, RunRecord, RunSource
from trainables.ppo.metrics import ENTROPY_SQUASHED, GRADIENT_DIAGNOSTICS, KL, KL_AFTER, RETURN_MEAN, STABILITY_METRICS

THRESHOLD_METHODS = ("vanilla", "subsample")
"""Methods of the compared arm (p = 1 is vanilla). skip_k runs also carry subsample_fraction = 1 and must
not be mistaken for the baseline."""
ARM_METHODS: tuple[str, ...] = ("steps_matched", "resampled")
"""The control arms, read beside the compared arm (never its baseline): steps_matched (every transition,
as many optimizer steps as subsample at the same p) and resampled (the same steps and minibatch size as
subsample at p, drawn afresh from all transitions each epoch)."""
MECHANISM_METRICS: tuple[str, ...] = tuple(dict.fromkeys((KL_AFTER, KL, ENTROPY_SQUASHED, *GRADIENT_DIAGNOSTICS)))
"""Inputs shown when present and not judged (the KL estimate not judged is among them)."""
READ_METRICS: tuple[str, ...] = tuple(dict.fromkeys((*STABILITY_METRICS, RETURN_MEAN, *MECHANISM_METRICS)))
"""Every metric the report reads from a trial run."""

USED_STATUSES: tuple[str, ...] = (names.STATUS_COMPLETED, names.STATUS_DIVERGED)
"""``trial_status`` values that enter the analysis (``diverged``: an outcome, see analysis.model.SeedRun)."""
LEFT_OUT_STATUSES: tuple[str, ...] = (names.STATUS_STOPPED, names.STATUS_FAILED)
"""``trial_status`` values the loader leaves out and lists."""
PARAM_ROLLOUT = "rollout_steps"
"""Config name of T, the rollout length (B_simple / T beside p*)."""


class ReportError(ValueError):
    """Bad input to the report (unknown experiment, no threshold runs); the message says what to fix."""


@dataclass(frozen=True)
class LoadedRuns:
    """What the loader found in the experiment."""

    runs: dict[RunKey, SeedRun]
    """The compared arm (vanilla/subsample) with status completed or diverged."""
    arms: dict[str, dict[RunKey, SeedRun]]
    """Control-arm method -> its runs with status completed or diverged (only the arms present)."""
    left_out: list[str]
    """One line per run left out because of its status (stopped, failed, unknown)."""
    notes: list[str]
    """Everything else skipped or assumed."""
    rollout_steps: dict[str, float] = field(default_factory=dict)
    """env_id -> rollout_steps param of its p = 1 runs (when recorded)."""


def find_experiment(client: MlflowClient, name: str | None) -> Experiment:
    """The named experiment, or the only one holding threshold runs when no name is given."""
    if name is not None:
        experiment = client.get_experiment_by_name(name)
        if experiment is None:
            listed = ", ".join(sorted(e.name for e in client.search_experiments())) or "none"
            raise ReportError(f"unknown experiment {name!r} at {client.tracking_uri}; experiments: {listed}")
        return experiment
    experiments, with_runs = store.experiments_with(client, store.trial_filter(names.STAGE_THRESHOLD))
    if len(with_runs) == 1:
        return with_runs[0]
    if not with_runs:
        listed = ", ".join(sorted(e.name for e in experiments)) or "none"
        raise ReportError(f"no experiment at {client.tracking_uri} has threshold-stage runs (experiments: "
                          f"{listed}); run a threshold stage first, or pass --tracking-uri")
    listed = ", ".join(sorted(e.name for e in with_runs))
    raise ReportError(f"several experiments have threshold-stage runs ({listed}); pick one with --experiment")


def _histories(source: RunSource, run: RunRecord) -> dict[str, History]:
    out: dict[str, History] = {}
    for metric in READ_METRICS:
        if metric not in run.metrics:  # never logged: skip the round trip
            continue
        steps, values = source.history(run.run_id, metric)
        if steps.size:
            out[metric] = History(steps, values)
    return out


def load_threshold_runs(client: MlflowClient, experiment: Experiment, stage_run_id: str | None = None) -> LoadedRuns:
    """:func:`load_runs` of an MLflow experiment."""
    return load_runs(MlflowRunSource(client, experiment), stage_run_id)


def load_runs(source: RunSource, stage_run_id: str | None = None) -> LoadedRuns:
    """Every usable threshold-stage trial run of the source, by arm, with what was left out and why.

    ``stage_run_id``: only the runs nested under that threshold stage run; None: those of
    :func:`analysed_stage` (so that a stage run afresh is not mixed with an earlier one), else every
    threshold trial run (stores written before stage runs). A missing
    ``trial_status`` tag counts as completed (stores written before the tag), unless the run is still
RUNNING (its trial is training: left out and listed). If one (env, p, seed) of an
    arm appears twice, the later run is kept.
    """
    notes: list[str] = []
    left_out: list[str] = []
    if stage_run_id is None:
        stage = analysed_stage(source)
        stage_run_id = stage.run_id if stage is not None else None
    found = source.trial_runs(stage_run_id)
    if not found:
        raise ReportError(f"experiment {source.name!r} has no threshold-stage runs "
                          f"(tags {names.TAG_ROLE}={names.ROLE_TRIAL}, "
                          f"{names.TAG_STAGE}={names.STAGE_THRESHOLD})")
    chosen: dict[tuple[str, RunKey], RunRecord] = {}
    for run in sorted(found, key=lambda r: r.start_time):
        tags, run_id = run.tags, run.run_id
        missing = [t for t in (names.TAG_ENV, names.TAG_P, names.TAG_SEED) if t not in tags]
        if missing:
            notes.append(f"run {run_id}: skipped, tag(s) {', '.join(missing)} missing")
            continue
        method = tags.get(names.TAG_METHOD, "subsample")
        if method in THRESHOLD_METHODS:
            arm = "subsample"
        elif method in ARM_METHODS:
            arm = method
        else:
            notes.append(f"run {run_id}: skipped, method {method!r} is not one of "
                         f"{', '.join((*THRESHOLD_METHODS, *ARM_METHODS))}")
            continue
        try:
            key = RunKey(tags[names.TAG_ENV], float(tags[names.TAG_P]), int(float(tags[names.TAG_SEED])))
        except ValueError:
            notes.append(f"run {run_id}: skipped, tags {names.TAG_P}={tags[names.TAG_P]!r} / "
                         f"{names.TAG_SEED}={tags[names.TAG_SEED]!r} are not numbers")
            continue
        status = tags.get(names.TAG_TRIAL_STATUS, names.STATUS_COMPLETED)
        where = f"env {key.env_id!r} {method} p={key.p:g} seed={key.seed} (run {run_id})"
        if names.TAG_TRIAL_STATUS not in tags and run.status == "RUNNING":
            # Its trial is still training (a study looked at mid-wave): its histories stop part-way.
            left_out.append(f"{where}: still running (no trial_status yet)")
            continue
        if status not in USED_STATUSES:
            why = "" if status in LEFT_OUT_STATUSES else f" (not one of {', '.join(USED_STATUSES)})"
            left_out.append(f"{where}: trial_status {status!r}{why}")
            continue
        if (arm, key) in chosen:
            notes.append(f"env {key.env_id!r} {arm} p={key.p:g} seed={key.seed}: two runs "
                         f"({chosen[(arm, key)].run_id}, {run_id}); using the later one")
        chosen[(arm, key)] = run
    if not any(arm == "subsample" for arm, _ in chosen):
        raise ReportError(f"experiment {source.name!r}: no usable threshold-stage runs of method "
                          f"{' or '.join(THRESHOLD_METHODS)} ({len(left_out)} left out by status, "
                          f"{len(notes)} skipped: " + "; ".join([*left_out, *notes][:3]) + ")")
    runs: dict[RunKey, SeedRun] = {}
    arm_runs: dict[str, dict[RunKey, SeedRun]] = {}
    rollout: dict[str, float] = {}
    for (arm, key), run in chosen.items():
        seed_run = SeedRun(_histories(source, run), run.tags.get(names.TAG_TRIAL_STATUS, names.STATUS_COMPLETED))
        if arm == "subsample":
            runs[key] = seed_run
        else:
            arm_runs.setdefault(arm, {})[key] = seed_run
        if arm == "subsample" and key.p == BASELINE_P and PARAM_ROLLOUT in run.params:
            try:
                rollout[key.env_id] = float(run.params[PARAM_ROLLOUT])
            except ValueError:
                pass
    return LoadedRuns(runs, arm_runs, left_out, notes, rollout)


def analysed_stage(source: RunSource) -> RunRecord | None:
    """The latest threshold stage run that holds threshold trial runs (None: no stage run has any)."""
    for stage in sorted(source.stage_runs(), key=lambda r: r.start_time, reverse=True):
        if source.trial_runs(stage.run_id, limit=1):
            return stage
    return None


def analysed_stage_run(client: MlflowClient, experiment: Experiment) -> Run | None:
    """:func:`analysed_stage` of an MLflow experiment, as its MLflow run."""
    stage = analysed_stage(MlflowRunSource(client, experiment))
    return client.get_run(stage.run_id) if stage is not None else None


def analysis_runs(client: MlflowClient, experiment: Experiment, stage_run_id: str | None) -> list[Run]:
    """The live analysis runs of one threshold stage run (what a new report of it replaces); None: the
    analysis runs nested under no stage run (stores written before stage runs). Those of other stage
    runs are kept."""
    found = store.search_all(client, experiment.experiment_id, f"tags.{names.TAG_ROLE} = '{names.ROLE_ANALYSIS}' "
                                f"and tags.{names.TAG_STAGE} = '{names.STAGE_THRESHOLD}'")
    return [r for r in found if r.data.tags.get(names.TAG_PARENT) == stage_run_id]


@dataclass(frozen=True)
class AnalysisSettings:
    """What a threshold analysis uses beyond the runs; the threshold stage run records it as params
    (``names.PARAM_MARGINS``, ``PARAM_ALPHA``, ``PARAM_LOOKS``, ``PARAM_KL_ESTIMATE``, ``PARAM_MAX_SEEDS``)
    so that a report written by hand later analyses the stage as the study did."""

    margins: Margins
    """The declared margins (defaults with the study file's overrides)."""
    alpha: float = DEFAULT_ALPHA
    """Overall error rate of an equivalence claim."""
    looks: int = 1
    """Planned looks (seed waves) alpha is split over."""
    kl_estimate: str = DEFAULT_KL_ESTIMATE
    """Which logged KL the kl criteria judge."""
    max_seeds: int | None = None
    """The plan's largest seeds per p (None: not known)."""

    def to_params(self) -> dict[str, str]:
        """The stage run's params."""
        params = {names.PARAM_MARGINS: json.dumps(self.margins.to_dict(), sort_keys=True),
                  names.PARAM_ALPHA: repr(float(self.alpha)), names.PARAM_LOOKS: str(int(self.looks)),
                  names.PARAM_KL_ESTIMATE: self.kl_estimate}
        if self.max_seeds is not None:
            params[names.PARAM_MAX_SEEDS] = str(int(self.max_seeds))
        return params

    @classmethod
    def from_params(cls, params: Mapping[str, str]) -> AnalysisSettings | None:
        """The settings a stage run recorded; None when it recorded none (a store written before they
        were recorded). A stage run from before kl_estimate was recorded judged the in-update ``kl``.
        Raises ReportError for a recorded value that cannot be read."""
        if not any(k in params for k in (names.PARAM_MARGINS, names.PARAM_ALPHA, names.PARAM_LOOKS)):
            return None
        try:
            margins = Margins.from_dict(json.loads(params.get(names.PARAM_MARGINS, "{}")), names.PARAM_MARGINS)
            kl_estimate = params.get(names.PARAM_KL_ESTIMATE, KL)
            if kl_estimate not in KL_ESTIMATES:
                raise ValueError(f"{names.PARAM_KL_ESTIMATE} = {kl_estimate!r} is not one of "
                                 f"{', '.join(KL_ESTIMATES)}")
            max_seeds = params.get(names.PARAM_MAX_SEEDS)
            return cls(margins, float(params.get(names.PARAM_ALPHA, DEFAULT_ALPHA)),
                       int(params.get(names.PARAM_LOOKS, 1)), kl_estimate,
                       int(max_seeds) if max_seeds is not None else None)
        except (ValueError, TypeError) as exc:  # MarginError is a ValueError, as is a JSON error
            raise ReportError(f"the threshold stage run's analysis params cannot be read: {exc}") from None


def extended_params(params: Mapping[str, str], tags: Mapping[str, str]) -> dict[str, str]:
    """A threshold stage run's params with its last seed-plan extension applied (``names.TAG_EXTENSIONS``:
    the params keep the plan the stage started with; an extension changes the looks and the seed maximum).
    Raises ReportError for an extension tag that cannot be read."""
    out = dict(params)
    raw = tags.get(names.TAG_EXTENSIONS)
    if not raw:
        return out
    try:
        last = json.loads(raw)[-1]
        out[names.PARAM_LOOKS] = str(int(last["looks"]))
        out[names.PARAM_MAX_SEEDS] = str(int(last["max_seeds"]))
    except (ValueError, TypeError, KeyError, IndexError) as exc:
        raise ReportError(f"the threshold stage run's tag {names.TAG_EXTENSIONS} cannot be read: {exc}") from None
    return out


def recorded_settings(client: MlflowClient, experiment_name: str) -> AnalysisSettings:
    """:func:`source_settings` of an MLflow experiment."""
    return source_settings(MlflowRunSource(client, find_experiment(client, experiment_name)))


def source_settings(source: RunSource) -> AnalysisSettings:
    """The analysis settings the analysed threshold stage run recorded; else the defaults, with a printed
    note (a store written before the settings were recorded, or runs under no stage run)."""
    stage = analysed_stage(source)
    settings = AnalysisSettings.from_params(extended_params(stage.params, stage.tags)) if stage is not None else None
    if settings is not None:
        return settings
    where = f"stage run {stage.run_id}" if stage is not None else "no threshold stage run"
    print(f"note: {where} records no analysis settings; using the default margins, alpha {DEFAULT_ALPHA:g}, "
          f"1 look and {DEFAULT_KL_ESTIMATE} (a study's margins overrides and seed waves are not known here)")
    return AnalysisSettings(Margins())

