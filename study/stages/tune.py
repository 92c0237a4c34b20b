"""The tune stage: ASHA (time attribute env_steps) stops weak configurations while seeded Optuna TPE
proposes them (``study.search``), or a small all-choice space runs as a grid, costliest first; every
trial trains ``seeds_per_trial`` seeds and is ranked by their mean eval_return (``score``: -inf once a
seed diverges). It leaves the best settings per p in the state file and ``best_config.json``, the search
it really ran in the state (``search``), and, when Optuna searched, the Optuna study (``optuna.db``).
"""

from __future__ import annotations

import itertools
import json
import math
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from records import names as N
from study.preflight import is_uri
from study.spec import StudySpec, TuneStageSpec, steps_text
from study.stages.common import (Context, _fit, _finish, _new_wave, _print_failures, _seed_summary, _stage_run,
                                 failed_trials, tune_seeds)
from study.stages.recovery import recovered_tune_trials
from study.state import FAILED, FINISHED
from trainables.trial_config import p_key


def tune_plan(spec: StudySpec) -> dict[str, Any]:
    """Everything that decides what the tune stage's trials run (its fingerprint's input)."""
    t = spec.tune
    assert t is not None
    return {"stage": N.STAGE_TUNE, "base_config": spec.base_config().to_dict(),
            "space": {k: [d.kind, list(d.values)] for k, d in t.space.items()},
            "num_samples": t.num_samples, "budget_steps": t.budget_steps, "seeds": tune_seeds(spec),
            "scheduler": [t.scheduler, t.grace, t.reduction_factor], "search": [t.search, t.search_seed],
            "report_every_steps": spec.report_steps(t.budget_steps)}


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


COST_KEYS: tuple[str, ...] = ("d_model", "update_epochs")
"""The swept keys that drive a trial's cost: the networks' width (acting and update, squared) and the
update's epochs."""


def asha_line(results: Any, budget_steps: int) -> str:
    """"[tune] ASHA stopped S of N trials before B steps", counting only trials that ended without an
    error short of the budget; the trials that failed for good are counted apart (they were not stopped)."""
    failed = sum(1 for r in results if r.error is not None)
    stopped = sum(1 for r in results
                  if r.error is None and r.metrics and r.metrics.get("env_steps", 0) < budget_steps)
    line = f"[tune] ASHA stopped {stopped} of {len(results)} trials before {steps_text(budget_steps)} steps"
    if failed:
        line += f"; {failed} failed (not stopped by ASHA; named at the end)"
    return line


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


def search_used(t: TuneStageSpec) -> str:
    """Which search the tune stage really runs, in words (the plan's note, the log, the state's
    ``search``): a grid when the space is enumerated (:func:`enumerates`; no Optuna then, whatever
    ``search`` says), else Optuna's TPE or Tune's random search, with their seed."""
    if enumerates(t):
        return (f"grid: each of the {int(t.space_size)} configurations once, costliest first "
                f"(no searcher; search {t.search!r} would apply to a space larger than num_samples)")
    return f"optuna TPE (seed {t.search_seed})" if t.search == "optuna" else f"random (seed {t.search_seed})"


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
    enumerate_space = enumerates(t)
    run.result["search"] = search_used(t)
    if not enumerate_space and t.search == "optuna":  # the only case with an Optuna study
        run.result["optuna_study"] = f"{spec.name}-{wave.path.rsplit('/', 1)[-1]}"
    else:
        run.result.pop("optuna_study", None)
    print(f"[tune] search: {run.result['search']}")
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
        print(asha_line(results, t.budget_steps))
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


IMPORTANCE_MIN_TRIALS = 8
"""Complete trials with distinct settings the importance plot needs: Optuna's fANOVA fits a random forest
to them, and on fewer (a test's 3-trial study) its ranking is noise, drawn for about a CPU-second. The
default studies search 9 to 12 trials."""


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
    distinct = len({tuple(sorted(t.params.items())) for t in complete})
    if distinct >= IMPORTANCE_MIN_TRIALS:
        plots.append(("optuna_importance.png", ovm.plot_param_importances))
    else:
        print(f"[tune] no optuna_importance.png: {distinct} distinct complete trial(s); the importance "
              f"(fANOVA's random forest) needs at least {IMPORTANCE_MIN_TRIALS}")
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
