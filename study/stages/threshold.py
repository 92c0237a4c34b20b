"""The threshold stage: every p of the grid (and the control arms) with the same settings (module
``study.spec``: ``settings``), in trials of ``seeds_per_trial`` seeds, full budget, no early stopping;
seeds come in waves where the answer is still open (``open_p_after_waves``, the analysis of the runs so
far). Then the threshold report.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from records import names as N
from study.spec import StudySpec, ThresholdStageSpec, steps_text
from study.stages.common import (Context, StageOutcome, _fit, _finish, _new_wave, _print_failures, _seed_summary,
                                 _stage_run, cell_name, check_resumable, failed_trials, seed_groups, trial_cell)
from study.stages.recovery import _rerun_recovered_wave
from study.state import FAILED, FINISHED, StageState, Wave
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
    """The p values that wave ``k`` (0-based) adds seeds to, from an analysis of the stage's runs so far;
    None when no analysis is possible (e.g. every p = 1 trial failed for good): a warning line says why
    and the stage adds no more waves (``--resume`` retries the failed trials, then goes on).

    The p are those of :func:`analysis.schedule.next_wave`: the model-free walk's edge, the model-based
    bound (:mod:`analysis.dose`) and the threshold stage's ``settle`` list, on the settleable criteria,
    with p = 1 whenever any p gets seeds, in the schedule's priority order (p = 1 first, then the p that
    serve the most reasons), so a budget check that trims the list from the end keeps the most useful.
    The console gets one line per p saying why; the stage run gets
    the choice as the tag ``schedule.wave<k+1>`` (JSON: ps, reasons, why_none), which the report's
    "Waves" part reads.

    The same analysis as the final report (``analysis``, the study's margins), with alpha spent over the
    planned looks (``SeedPlan.looks``) as the report spends it (O'Brien-Fleming at the information
    fraction the baseline's seeds reached), so each look is one of the looks the report's method section
    counts.
    """
    from mlflow.tracking import MlflowClient

    from analysis import analyse
    from analysis.dose import env_dose
    from analysis.loader import load_threshold_runs
    from analysis.margins import env_facts
    from analysis.report import SPENDING, headline
    from analysis.schedule import Plan, next_wave, planned_level, states, wave_tag
    from trainables.ppo.metrics import STABILITY_METRICS

    th = ctx.spec.threshold
    assert th is not None
    client = MlflowClient(ctx.tracking_uri)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the final report lists what the analysis warns about
            loaded = load_threshold_runs(client, client.get_experiment(ctx.experiment_id), stage_run_id)
            envs = sorted({key.env_id for key in loaded.runs})
            facts = {e: env_facts(e, ctx.spec.env_kwargs, ctx.spec.env_module, ctx.spec.return_range) for e in envs}
            analysis = analyse(loaded.runs, facts, th.margins, looks=th.seeds.looks,
                               kl_estimate=th.kl_estimate, max_seeds=th.seeds.max, spending=SPENDING)
    except ValueError as exc:  # ReportError, ThresholdError, MarginError: the runs so far cannot be analysed
        print(f"[threshold] warning: no analysis before wave {k + 1} ({exc}); no more waves are added")
        return None
    opened: list[float] = []  # the schedule's priority order (p = 1 first), so a budget that trims keeps the head
    choices = {}
    for env_id, env in analysis.envs.items():
        print(f"[threshold] analysis so far ({env_id}): {headline(env)}, stop: {env.stop_reason}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            dose = env_dose(env_id, env.criterion_values, analysis.alpha_per_look, STABILITY_METRICS)
        wave = next_wave(states(env, dose, planned_level(th.seeds.looks, analysis.alpha, SPENDING)), Plan(th.p_grid, env.n_seeds, th.seeds.max, th.settle))
        for line in wave.lines():
            print(f"[threshold] wave {k + 1} ({env_id}): {line}")
        opened += [p for p in wave.ps if p not in opened]
        choices[env_id] = wave
    client.set_tag(stage_run_id, *wave_tag(k, choices))  # the report's "Waves" part reads it
    return opened


def trained_steps(budget_steps: int, rollout_steps: int) -> int:
    """Env steps one seed run trains: the per-seed budget in whole rollouts."""
    return math.ceil(budget_steps / rollout_steps) * rollout_steps


def wave_price(th: ThresholdStageSpec, ps: Sequence[float], seeds: int, rollout_steps: int) -> int:
    """Env steps of a wave: its cells (every p, and the controls at those of them in control_ps) x its
    seeds x the per-seed budget (whole rollouts)."""
    return len(th.cells(list(ps))) * seeds * trained_steps(th.budget_steps, rollout_steps)


def waves_spent(th: ThresholdStageSpec, waves: Sequence[Wave], rollout_steps: int) -> tuple[int, float | None]:
    """(env steps, wall seconds) of the stage's waves so far, priced as :func:`wave_price`; the seconds
    None when a wave has no measured wall time (its summary lacks ``wall_time_s``)."""
    steps, seconds = 0, 0.0
    for wave in waves:
        ps = sorted({t["p"] for t in wave.trials}, reverse=True)
        seeds = len({s for t in wave.trials for s in t["seeds"]})
        steps += wave_price(th, ps, seeds, rollout_steps)
        wall = wave.summary.get("wall_time_s")
        seconds = None if seconds is None or wall is None else seconds + float(wall)
    return steps, seconds


def budget_stop(th: ThresholdStageSpec, waves: Sequence[Wave], ps: Sequence[float], seeds: int,
                rollout_steps: int, k: int) -> str | None:
    """The console line that stops the stage when wave ``k`` (0-based) of ``ps`` x ``seeds`` would pass
    the stage's budget (``threshold.budget``); None when it fits (or there is no budget).

    The env steps cap compares the stage's priced env steps so far plus this wave's with the budget; the
    hours cap converts the hours left to env steps at the rate the waves so far ran at (their priced env
    steps over their wall time): without a measured wave there is no rate yet, and the wave runs."""
    budget = th.budget
    if budget is None:
        return None
    price = wave_price(th, ps, seeds, rollout_steps)
    spent, seconds = waves_spent(th, waves, rollout_steps)
    head = f"[threshold] wave {k + 1} would take {steps_text(price)} env steps"
    if budget.env_steps is not None and spent + price > budget.env_steps:
        left = max(0.0, budget.env_steps - spent)
        return f"{head}; {steps_text(left)} left of the {steps_text(budget.env_steps)} budget: no more waves"
    if budget.hours is not None and seconds:
        rate = spent / seconds
        left_s = max(0.0, budget.hours * 3600 - seconds)
        if price / rate > left_s:
            return (f"{head} ({price / rate / 3600:.2g} h at the stage's measured {rate:,.0f} env steps/s); "
                    f"{left_s / 3600:.2g} h left of the {budget.hours:g} h budget: no more waves")
    return None


def fit_budget(th: ThresholdStageSpec, waves: Sequence[Wave], ps: Sequence[float], seeds: int,
               rollout_steps: int, k: int) -> tuple[list[float], str | None]:
    """The p of wave ``k`` that fit the budget: the schedule's list (priority order, p = 1 first) cut from
    its end while it passes the budget, down to p = 1 and one other p; with the stop line of
    :func:`budget_stop` when even that does not fit (None: it fits)."""
    kept = list(ps)
    stop = budget_stop(th, waves, kept, seeds, rollout_steps, k)
    while stop is not None and len(kept) > 2:
        kept = kept[:-1]
        stop = budget_stop(th, waves, kept, seeds, rollout_steps, k)
    return (list(ps), stop) if stop is not None else (kept, None)


def record_budget(ctx: Context, run: StageState, text: str) -> None:
    """The budget's outcome on the threshold stage run in MLflow (tag ``names.TAG_BUDGET``), where the
    report reads it."""
    from mlflow.tracking import MlflowClient

    MlflowClient(ctx.tracking_uri).set_tag(run.mlflow_run_id, N.TAG_BUDGET, text)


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
    from analysis.margins import PARAM_RETURN_RANGE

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
        **({"budget": th.budget.describe()} if th.budget is not None else {}),
        **({PARAM_RETURN_RANGE: json.dumps(list(spec.return_range))} if spec.return_range else {}),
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
                print(f"[threshold] wave {k + 1}: no p left open; the answer is settled and the settle list decided" if not ps else
                      f"[threshold] wave {k + 1}: no seeds left in the plan")
                break
            wanted = list(ps)
            ps, stop = fit_budget(th, run.waves, ps, len(seeds), spec.rollout_steps(), k)
            if stop is None and len(ps) < len(wanted):
                print(f"[threshold] wave {k + 1}: within the budget only p = " + ", ".join(f"{p:g}" for p in ps)
                      + " of the schedule's " + ", ".join(f"{p:g}" for p in wanted))
            if stop is not None:  # even the smallest useful wave would pass the stage's budget
                print(stop)
                record_budget(ctx, run, stop.removeprefix("[threshold] "))
                break
            groups = seed_groups(seeds, spec.seeds_per_trial)
            wave = _new_wave(ctx, N.STAGE_THRESHOLD, run, [{"p": p, "seeds": g} for p in ps for g in groups])
            if k:
                print(f"[threshold] wave {k + 1}: seeds {seeds[0]}-{seeds[-1]} for p = "
                      + ", ".join(f"{p:g}" for p in ps) + " (the schedule's reasons above)")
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

        wave_started = time.monotonic()
        if wave.recovered:
            results = _rerun_recovered_wave(ctx, run, k, wave, ps, seeds, params, tune_config, describe)
        else:
            results = _fit(ctx, N.STAGE_THRESHOLD, run, wave, param_space, tune_config, th.budget_steps, trials,
                           len(cells) * len(seeds), ("subsample_fraction", "method"), describe)
        wave.failed = failed_trials(results)
        # The wall time of this session's part of the wave: the hours budget's rate (budget_stop).
        wave.summary = {**_seed_summary(results), "wall_time_s": time.monotonic() - wave_started
                        + float(wave.summary.get("wall_time_s", 0.0))}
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
    print_final_returns(ctx.tracking_uri, ctx.experiment_id, run.mlflow_run_id)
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


def print_final_returns(tracking_uri: str, experiment_id: str, stage_run_id: str) -> None:
    """Seed-mean final eval_return per cell (p, arm) of the stage's runs, every wave: the report's
    statistic (each seed's mean of its evaluations in the last Windows.final_fraction of training,
    analysis.criteria.final_return; a diverged seed counts as the random policy's return)."""
    from mlflow.tracking import MlflowClient

    from analysis.criteria import final_return
    from analysis.loader import load_threshold_runs
    from analysis.margins import env_facts
    from analysis.model import Span, Windows
    from analysis.report import stage_env

    from mlflow.exceptions import MlflowException

    client = MlflowClient(tracking_uri)
    try:
        loaded = load_threshold_runs(client, client.get_experiment(experiment_id), stage_run_id)
    except (ValueError, MlflowException) as exc:  # ReportError: no usable runs; or the store failed
        print(f"\nthreshold stage, final eval_return: none ({exc})")
        return
    fraction = Windows().final_fraction
    groups = [("subsample", loaded.runs), *loaded.arms.items()]
    for env_id in sorted({k.env_id for k in loaded.runs}):
        budget = max(r.last_step for k, r in loaded.runs.items() if k.env_id == env_id)
        span = Span((1.0 - fraction) * budget, budget)
        diverged = any(r.status == N.STATUS_DIVERGED for _, g in groups for k, r in g.items() if k.env_id == env_id)
        # Only a diverged seed needs it (measured for an environment outside the table: seconds).
        random_return = (env_facts(env_id, **stage_env(client.get_run(stage_run_id).data.params)).random_return
                         if diverged else math.nan)
        by_cell: dict[tuple[float, str], list[float]] = {}
        for arm, group in groups:
            for key, seed_run in group.items():
                if key.env_id == env_id:
                    value = final_return(seed_run, span, random_return)[0]
                    if math.isfinite(value):
                        by_cell.setdefault((key.p, arm), []).append(value)
        print(f"\nthreshold stage, final eval_return of {env_id} (as in the report: each seed's mean of its "
              f"evaluations in the last {fraction:.0%} of training, env_steps {span.start:g}-{span.end:g}; "
              "mean over seeds):")
        for (p, arm), values in sorted(by_cell.items(), key=lambda item: (-item[0][0], item[0][1] != "subsample",
                                                                          item[0][1])):
            cell = f"p={p:g}" + ("" if arm == "subsample" else f" {arm}")
            print(f"  {cell:<22} {sum(values) / len(values):9.2f}  ({len(values)} seed(s))")
