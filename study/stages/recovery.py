"""Resuming from MLflow alone (the Tune storage is gone): the study's state rebuilt from the stage
runs' mirrored state (``recover_state``), which seed runs MLflow holds complete, the tune trials that
count as they are (``recovered_tune_trials``), and the threshold trials that run again
(``missing_threshold_trials``, ``_rerun_recovered_wave``).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from records import names as N
from study.spec import THRESHOLD_ARMS
from study.stages.common import Context, _fit, cell_name, failed_trials, seed_groups, tune_seeds
from study.state import FINISHED, StageState, Wave
from trainables.trial_config import p_key


def recover_state(ctx: Context) -> list[str]:
    """``--resume`` found no state file on the storage: rebuild the study's state from MLflow, where each
    stage run holds its stage's state (``study_state/<stage>.json``, mirrored at every save), into
    ``ctx.state``; the caller saves it once the resume is accepted, so that a refused resume leaves no
    state behind. Returns what it did, as lines.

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
        if data.get("fingerprint") not in recorded_fingerprints(run):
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
    return notes


def recorded_fingerprints(run: Any) -> set[str | None]:
    """The plans a stage run ran under: its fingerprint param and those of its seed-plan extensions."""
    try:
        extended = {e.get("fingerprint") for e in json.loads(run.data.tags.get(N.TAG_EXTENSIONS) or "[]")}
    except (ValueError, AttributeError):
        extended = set()
    return {run.data.params.get("fingerprint"), *extended}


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
