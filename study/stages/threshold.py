"""The threshold stage: every p of the grid (and the control arms) with the same settings (module
``study.spec``: ``settings``), in trials of ``seeds_per_trial`` seeds, full budget, no early stopping;
seeds come in waves where the answer is still open (``open_p_after_waves``, the analysis of the runs so
far). Then the threshold report.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from records import names as N
from study.spec import StudySpec
from study.stages.common import (Context, StageOutcome, _fit, _finish, _new_wave, _print_failures, _seed_summary,
                                 _stage_run, cell_name, check_resumable, failed_trials, seed_groups, trial_cell)
from study.stages.recovery import _rerun_recovered_wave
from study.state import FAILED, FINISHED
from trainables.trial_config import resolve_config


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
    from analysis.loader import load_threshold_runs
    from analysis.report import SPENDING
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


def settings_line(spec: StudySpec, used: dict[str, Any]) -> str:
    """"[threshold] settings: ..." naming where the settings come from: the tune stage's choice, else the
    preset, or (``"preset": None``) the PPOConfig defaults with the file's base."""
    th = spec.threshold
    assert th is not None
    if spec.preset is None:
        base = "the PPOConfig defaults (no preset)" + (" with the file's base" if spec.base else "")
        column = f"{base}: no preset, so every p runs the same settings"
    else:
        base = f"the '{spec.preset}' preset" + (" with the file's base" if spec.base else "")
        column = f"the {spec.preset} preset's column of each p"
    text = {"baseline": f"(every p runs the p = 1 settings: {used.get('1') or base})",
            "paper_table": f"({column})",
            "per_p": f"(each p with the tune stage's best: {used or 'none: ' + base})"}[th.settings]
    return f"[threshold] settings: {th.settings} {text}"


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
    print(settings_line(spec, params.get("per_p") or {}))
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
        from study.views import after_wave  # the per-seed values the report compares, as run metrics

        after_wave(ctx.tracking_uri, ctx.experiment_id, AnalysisSettings(
            th.margins, looks=th.seeds.looks, kl_estimate=th.kl_estimate, max_seeds=th.seeds.max), k)
    failed = [f for w in run.waves for f in w.failed]
    _finish(ctx, N.STAGE_THRESHOLD, run, failed, sum_summaries([w.summary for w in run.waves]), started)
    _print_failures(N.STAGE_THRESHOLD, failed)
    print_final_returns(session_results)
    return StageOutcome(failed=failed)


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
