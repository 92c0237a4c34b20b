"""``python -m study.run SEARCH_SPACE_FILE``: run a study's tune and threshold stages on Ray Tune.

Embedded defaults: a local Ray with the machine's cores, MLflow at ``sqlite:///mlflow.db`` in the working
directory (a plain ``mlflow ui`` there shows the study) and Tune storage in ``./ray_results`` (so an
interrupted study can be resumed with ``--resume``). ``--smoke`` is the local two-core test mode.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Tune's default CSV and TensorBoard loggers would duplicate what MLflow records (and TensorBoard cannot
# take the per-update history list); only the JSON logger is kept (Tune's ResultGrid reads it). The
# snapshot warning fires on every tiny smoke trial.
os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")
os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")

from study import names as N  # noqa: E402
from study.spec import SpecError, StudySpec, load_study, smoke_variant, steps_text  # noqa: E402

MAX_CHECKPOINTS_PER_TRIAL = 20
"""A trial saves its state about this many times over its budget (and at the end)."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m study.run", description=__doc__.split("\n")[0])
    parser.add_argument("file", type=Path, help="search-space file, e.g. search_spaces/hopper.py")
    parser.add_argument("--stage", choices=N.STAGES, help="run one stage only (default: both)")
    parser.add_argument("--smoke", action="store_true",
                        help="local two-core test mode: tiny budgets, a few trials of both stages")
    parser.add_argument("--address", default=None,
                        help="Ray cluster address (default: $RAY_ADDRESS, else a local Ray)")
    parser.add_argument("--num-cpus", type=int, default=None,
                        help="CPUs of the local Ray (default: all; --smoke: 2)")
    parser.add_argument("--tracking-uri", default=None,
                        help=f"MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else {N.DEFAULT_TRACKING_URI})")
    parser.add_argument("--storage-path", default=None,
                        help="Tune storage: a folder every node can reach, or a URI such as s3://... "
                             "(default: ./ray_results)")
    parser.add_argument("--dry-run", action="store_true",
                        help="print the plan and a wall-time estimate from a 3 s measured rate; no Ray")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted study")
    return parser


# ---------------------------------------------------------------------------------------------- plan
@dataclass
class StagePlan:
    """What one stage will run."""

    stage: str
    trials: int
    budget_steps: int
    max_env_steps: int
    notes: list[str] = field(default_factory=list)


def plan(spec: StudySpec, stages: tuple[str, ...]) -> list[StagePlan]:
    plans = []
    if "tune" in stages and spec.tune is not None:
        t = spec.tune
        notes = [f"sweeps {', '.join(f'{k} {d.kind} {list(d.values)}' for k, d in t.space.items())}",
                 f"search {t.search} (seed {t.search_seed}), scheduler {t.scheduler}"
                 + (f" (time attr env_steps, grace {steps_text(t.grace)}, reduction {t.reduction_factor:g})"
                    if t.scheduler == "asha" else "")]
        notes.append(report_note(spec, t.budget_steps))
        plans.append(StagePlan("tune", t.num_samples, t.budget_steps, t.num_samples * t.budget_steps, notes))
    if "threshold" in stages and spec.threshold is not None:
        th = spec.threshold
        notes = [f"p grid {list(th.p_grid)} x seeds {list(th.seeds)}, no early stopping",
                 "companion settings: the tune stage's best per p, else the paper table",
                 report_note(spec, th.budget_steps)]
        plans.append(StagePlan("threshold", th.num_trials, th.budget_steps, th.num_trials * th.budget_steps, notes))
    return plans


def report_note(spec: StudySpec, budget_steps: int) -> str:
    """How often a stage's trials report to Tune (and are checkpointed), as a plan line."""
    from trainables.tune_trainable import updates_per_report

    rollout = spec.rollout_steps()
    report_steps, every = stage_intervals(spec, budget_steps)
    updates = updates_per_report(report_steps, rollout)
    return (f"a Tune report every {updates} update(s) ({steps_text(updates * rollout)} env steps), "
            f"a checkpoint every {every} report(s)")


def measure_rate(spec: StudySpec, seconds: float = 3.0) -> float:
    """Env steps per second of one trial of the study's base config at p = 1, measured on this machine.

    Runs the real core (no Ray) for about ``seconds``, evaluation included, with the trial's torch
    threads. p < 1 trains faster (fewer transitions in the update), so this bounds the rate from below.
    """
    import torch

    from trainables.ppo.trainer import PPOTrainer
    from trainables.tune_trainable import resolve_config

    torch.set_num_threads(spec.cpus_per_trial)
    config = resolve_config({**spec.base_params(), "total_steps": 10**12, "seed": 0})
    trainer = PPOTrainer(config)
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        trainer.train_iteration()
    rate = trainer.env_steps / (time.perf_counter() - start)
    trainer.close()
    return rate


def duration_text(seconds: float) -> str:
    """42 -> '42 s', 600 -> '10 min', 9000 -> '2.5 h'."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def print_estimate(spec: StudySpec, plans: list[StagePlan], num_cpus: int) -> None:
    """Wall-time estimate per stage from a short measured rate: env steps / (rate x trials at once)."""
    rate = measure_rate(spec)
    slots = max(1, num_cpus // spec.cpus_per_trial)
    print(f"  rough estimate: one trial trains {spec.env_id} at {rate:,.0f} env steps/s here (3 s alone, "
          f"p = 1, early training); {slots} trial(s) at a time on {num_cpus} CPUs")
    total = 0.0
    for p in plans:
        seconds = p.max_env_steps / (rate * min(slots, p.trials))
        total += seconds
        bound = " at most (ASHA stops weak trials earlier)" if p.stage == "tune" else ""
        print(f"    stage {p.stage}: about {duration_text(seconds)}{bound}")
    print(f"    whole study: about {duration_text(total)}, plus Ray start-up and Tune's overhead (a few %)")


def print_plan(spec: StudySpec, plans: list[StagePlan]) -> None:
    print(f"study '{spec.name}' on {spec.env_id} (preset {spec.preset}) from {spec.path}")
    for p in plans:
        print(f"  stage {p.stage}: {p.trials} trials x up to {steps_text(p.budget_steps)} env steps "
              f"= at most {steps_text(p.max_env_steps)} env steps")
        for note in p.notes:
            print(f"    {note}")
    for warning in spec.warnings:
        print(f"  warning: {warning}")


# ------------------------------------------------------------------------------------------ progress
class Progress:
    """Console progress of a stage: a line per finished trial and a status line every ``every`` seconds.

    A finished trial's line shows the trial params named in ``keys`` (what the stage varies).
    """

    def __init__(self, stage: str, total: int, keys: tuple[str, ...], every: float = 30.0) -> None:
        self.stage, self.total, self.keys, self.every = stage, total, keys, every
        self.start = time.monotonic()
        self.last = self.start
        self.finished = 0

    def trial_finished(self, trial: Any, status: str) -> None:
        self.finished += 1
        varied = ", ".join(f"{k}={trial.config[k]}" for k in self.keys if k in trial.config)
        last = trial.last_result or {}
        eval_return = last.get("eval_return")
        print(f"[{self.stage}] {self.finished}/{self.total} {trial.trial_id} {status}: {varied} -> "
              f"eval_return {eval_return if eval_return is None else round(eval_return, 2)} at "
              f"{steps_text(last.get('env_steps') or 0)} steps", flush=True)

    def tick(self, trials: list) -> None:
        now = time.monotonic()
        if now - self.last < self.every:
            return
        self.last = now
        running = sum(1 for t in trials if t.status == "RUNNING")
        steps = sum((t.last_result or {}).get("env_steps", 0) for t in trials)
        print(f"[{self.stage}] {self.finished}/{self.total} done, {running} running, "
              f"{steps_text(steps)} env steps, {(now - self.start) / 60:.1f} min", flush=True)


# ------------------------------------------------------------------------------------------- stages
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


class StageAlreadyDone(Exception):
    """--resume found this stage finished; nothing to run."""


def checkpoint_every(budget_steps: int, rollout_steps: int, report_every_steps: int = 0) -> int:
    """Tune iterations between two checkpoints of a trial with this budget and report interval."""
    from trainables.tune_trainable import updates_per_report

    steps_per_iteration = updates_per_report(report_every_steps, rollout_steps) * rollout_steps
    return max(1, math.ceil(budget_steps / steps_per_iteration / MAX_CHECKPOINTS_PER_TRIAL))


def stage_intervals(spec: StudySpec, budget_steps: int) -> tuple[int, int]:
    """(the trainable's report_every_steps, Tune iterations between checkpoints) of a stage."""
    report_steps = spec.report_steps(budget_steps)
    return report_steps, checkpoint_every(budget_steps, spec.rollout_steps(), report_steps)


def _run_stage(spec: StudySpec, stage: str, param_space: dict[str, Any], tune_config: Any,
               storage: str, tracking_uri: str, experiment_id: str, resume: bool, budget: int,
               total: int, varied: tuple[str, ...]) -> tuple[Any, Any, str]:
    """Run (or, with ``resume``, continue) one stage on Tune; returns (results, MLflow client, stage run).

    Raises StudyInterrupted when the stage stopped before all its trials ended, and lists failed trials.

    Each fresh stage gets its own Tune experiment folder, recorded on the MLflow stage run as the tag
    ``tune_path``; --resume continues the latest unfinished stage run from that folder, and raises
    StageAlreadyDone when the latest stage run finished.
    """
    from mlflow.tracking import MlflowClient
    from ray import tune
    from ray.tune.logger import JsonLoggerCallback

    from study.tracking import MlflowTrialLogger, latest_stage_run, new_stage_run
    from trainables.tune_trainable import PPOTrainable

    client = MlflowClient(tracking_uri)
    progress = Progress(stage, total, varied)
    report_steps, every = stage_intervals(spec, budget)
    param_space = {**param_space, "report_every_steps": report_steps}
    trainable = tune.with_resources(PPOTrainable, {"cpu": spec.cpus_per_trial})
    # With a searcher Tune keeps one trial pending at a time by default, which starts trials one by one;
    # allow as many pending trials as can run at once.
    import ray

    slots = max(1, int(ray.cluster_resources().get("CPU", 1)) // spec.cpus_per_trial)
    os.environ.setdefault("TUNE_MAX_PENDING_TRIALS_PG", str(slots))

    previous = latest_stage_run(client, experiment_id, stage) if resume else None
    if previous is not None and previous.info.status == "FINISHED":
        raise StageAlreadyDone(previous.info.run_id)
    path = previous.data.tags.get(N.TAG_TUNE_PATH) if previous is not None else None
    if path and tune.Tuner.can_restore(path):
        print(f"[{stage}] resuming from {path}")
        parent = previous.info.run_id
        client.update_run(parent, status="RUNNING")
        tuner = tune.Tuner.restore(path, trainable=trainable, resume_unfinished=True, resume_errored=True)
        # The restored run config carries the pickled logger; give it this session's progress printer
        # (a private attribute of Tuner: Ray has no public accessor for the restored run config).
        for cb in tuner._local_tuner.get_run_config().callbacks or []:
            if isinstance(cb, MlflowTrialLogger):
                cb.progress = progress
    else:
        if resume:
            print(f"[{stage}] nothing to resume; starting the stage")
        run_name = f"{spec.name}-{stage}-{time.strftime('%Y%m%d-%H%M%S')}"
        parent = new_stage_run(client, experiment_id, stage, f"{storage.rstrip('/')}/{run_name}", {
            "study_file": str(spec.path), "env_id": spec.env_id, "preset": spec.preset,
            "trials": total, "budget_steps": budget})
        logger = MlflowTrialLogger(tracking_uri, experiment_id, parent, stage, progress=progress)

        class _Tick(tune.Callback):
            def on_step(self, iteration: int, trials: list, **info: Any) -> None:
                progress.tick(trials)

        run_config = tune.RunConfig(
            name=run_name, storage_path=storage, verbose=0,
            callbacks=[logger, _Tick(), JsonLoggerCallback()],
            checkpoint_config=tune.CheckpointConfig(checkpoint_frequency=every, checkpoint_at_end=True,
                                                    num_to_keep=2),
        )
        tuner = tune.Tuner(trainable, param_space=param_space, tune_config=tune_config, run_config=run_config)
    results = tuner.fit()
    _check_finished(stage, results, total)
    _print_failures(stage, results)
    return results, client, parent


def _print_failures(stage: str, results: Any) -> None:
    failed = _failures(results)
    if failed:
        print(f"[{stage}] {len(failed)} trial(s) failed (p/seed: error):", *failed, sep="\n  ", file=sys.stderr)


def best_per_p(results: Any) -> dict[str, dict[str, Any]]:
    """For each p tried in the tune stage, the trial that got furthest (env steps), then scored best."""
    from trainables.tune_trainable import p_key

    best: dict[str, tuple[tuple[float, float], dict[str, Any]]] = {}
    for result in results:
        if result.metrics is None or result.config is None:
            continue
        p = float(result.config.get("subsample_fraction", 1.0))
        eval_return = result.metrics.get("eval_return")
        score = (float(result.metrics.get("env_steps", 0)),
                 -math.inf if eval_return is None or math.isnan(eval_return) else float(eval_return))
        if p_key(p) not in best or score > best[p_key(p)][0]:
            best[p_key(p)] = (score, {"config": dict(result.config), "eval_return": score[1],
                                      "env_steps": score[0]})
    return {k: v[1] for k, v in sorted(best.items(), key=lambda kv: -float(kv[0]))}


def run_tune(spec: StudySpec, storage: str, tracking_uri: str, experiment_id: str,
             resume: bool) -> dict[str, dict[str, Any]]:
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler, FIFOScheduler
    from ray.tune.search.optuna import OptunaSearch

    t = spec.tune
    assert t is not None
    param_space = {**spec.base_params(), "total_steps": t.budget_steps, "seed": t.seed,
                   **{k: _tune_domain(d) for k, d in t.space.items()}}
    scheduler = (ASHAScheduler(time_attr="env_steps", max_t=t.budget_steps, grace_period=t.grace,
                               reduction_factor=t.reduction_factor)
                 if t.scheduler == "asha" else FIFOScheduler())
    # Optuna's TPE, seeded (its first proposals are seeded random draws, then TPE).
    search_alg = OptunaSearch(seed=t.search_seed) if t.search == "optuna" else None
    tune_config = tune.TuneConfig(metric="eval_return", mode="max", scheduler=scheduler,
                                  search_alg=search_alg, num_samples=t.num_samples, reuse_actors=True,
                                  trial_dirname_creator=lambda trial: trial.trial_id)
    results, client, parent = _run_stage(spec, "tune", param_space, tune_config, storage, tracking_uri,
                                         experiment_id, resume, t.budget_steps, t.num_samples,
                                         (*t.space, "seed"))
    if t.scheduler == "asha":
        stopped = sum(1 for r in results if r.metrics and r.metrics.get("env_steps", 0) < t.budget_steps)
        print(f"[tune] ASHA stopped {stopped} of {len(results)} trials before {steps_text(t.budget_steps)} steps")
    best = best_per_p(results)
    swept = set(t.space) - {"subsample_fraction"}
    chosen = {p: {k: v for k, v in b["config"].items() if k in swept} for p, b in best.items()}
    client.set_tag(parent, "best_per_p", json.dumps(chosen))
    client.set_terminated(parent, "FINISHED")
    print("\nbest settings per p (tune stage):")
    print(f"  {'p':>5}  {'eval_return':>11}  {'env_steps':>9}  settings")
    for p, b in best.items():
        print(f"  {p:>5}  {b['eval_return']:11.2f}  {steps_text(b['env_steps']):>9}  {chosen[p]}")
    return chosen


def latest_tune_choice(tracking_uri: str, experiment_id: str) -> dict[str, dict[str, Any]] | None:
    """The best-per-p settings of the latest finished tune stage of this experiment, if any."""
    from mlflow.tracking import MlflowClient

    runs = MlflowClient(tracking_uri).search_runs(
        [experiment_id], filter_string=f"tags.{N.TAG_ROLE} = '{N.ROLE_STAGE}' and tags.{N.TAG_STAGE} = 'tune'",
        order_by=["attributes.start_time DESC"])
    for run in runs:
        if "best_per_p" in run.data.tags:
            return json.loads(run.data.tags["best_per_p"])
    return None


def run_threshold(spec: StudySpec, storage: str, tracking_uri: str, experiment_id: str, resume: bool,
                  companions: dict[str, dict[str, Any]] | None) -> Any:
    from ray import tune

    th = spec.threshold
    assert th is not None
    from trainables.tune_trainable import p_key

    used = {p_key(p): (companions or {}).get(p_key(p), {}) for p in th.p_grid}
    print("[threshold] companion settings per p (tune stage's best, or 'paper' for the paper table): "
          + ", ".join(f"{p}: {settings or 'paper'}" for p, settings in used.items()))
    param_space = {**spec.base_params(), "total_steps": th.budget_steps,
                   "subsample_fraction": tune.grid_search(list(th.p_grid)),
                   "seed": tune.grid_search(list(th.seeds)), "companions": used}
    tune_config = tune.TuneConfig(num_samples=1, reuse_actors=True,
                                  trial_dirname_creator=lambda trial: trial.trial_id)
    results, client, parent = _run_stage(spec, "threshold", param_space, tune_config, storage,
                                         tracking_uri, experiment_id, resume, th.budget_steps, th.num_trials,
                                         ("subsample_fraction", "seed"))
    client.set_terminated(parent, "FINISHED")
    print("\nthreshold stage, final eval_return per p (mean ± sd over seeds):")
    by_p: dict[float, list[float]] = {}
    for result in results:
        if result.metrics and result.config:
            by_p.setdefault(float(result.config["subsample_fraction"]), []).append(
                float(result.metrics.get("eval_return", math.nan)))
    for p in sorted(by_p, reverse=True):
        values = by_p[p]
        sd = statistics.stdev(values) if len(values) > 1 else 0.0
        print(f"  p={p:<5g} {statistics.fmean(values):9.2f} ± {sd:7.2f}  ({len(values)} seeds)")
    return results


class StudyInterrupted(Exception):
    """A stage stopped before all its trials ended (Ctrl-C); its state is saved for --resume."""


def _check_finished(stage: str, results: Any, total: int) -> None:
    """Raise StudyInterrupted unless every trial ended (completed, stopped by ASHA, or failed).

    Tune marks the last result of every ended trial with done=True, whether it completed or its
    scheduler stopped it; a trial cut short by an interruption lacks it.
    """
    ended = sum(1 for r in results if r.error is not None or (r.metrics or {}).get("done"))
    if ended < total:
        raise StudyInterrupted(f"stage {stage}: {ended} of {total} trials ended")


def _failures(results: Any) -> list[str]:
    return [f"{r.config.get('subsample_fraction')}/{r.config.get('seed')}: {str(r.error).splitlines()[-1]}"
            for r in results if r.error is not None]


# --------------------------------------------------------------------------------------------- main
def _init_ray(args: argparse.Namespace) -> None:
    import ray

    address = args.address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, logging_level="WARNING", log_to_driver=False)
    else:
        num_cpus = args.num_cpus or (2 if args.smoke else None)
        ray.init(num_cpus=num_cpus, include_dashboard=False, logging_level="WARNING", log_to_driver=False)


def absolute_sqlite(uri: str) -> str:
    """``sqlite:///mlflow.db`` -> ``sqlite:////abs/dir/mlflow.db`` so every printout names one file."""
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri[len(prefix):].startswith("/"):
        return prefix + str(Path(uri[len(prefix):]).resolve())
    return uri


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        spec = load_study(args.file)
    except SpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.smoke:
        spec = smoke_variant(spec)
    stages = (args.stage,) if args.stage else spec.stages
    if args.stage and args.stage not in spec.stages:
        print(f"error: {spec.path} has no '{args.stage}' stage; stages there: {', '.join(spec.stages)}",
              file=sys.stderr)
        return 2
    plans = plan(spec, stages)
    print_plan(spec, plans)
    if args.dry_run:
        address = args.address or os.environ.get("RAY_ADDRESS")
        num_cpus = args.num_cpus or (2 if args.smoke else os.cpu_count() or 1)
        if address:
            print(f"  (cluster at {address}: its size is not queried in a dry run; the estimate assumes "
                  f"{num_cpus} CPUs, set --num-cpus to the cluster's)")
        print_estimate(spec, plans, num_cpus)
        return 0

    tracking_uri = absolute_sqlite(args.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI")
                                   or N.DEFAULT_TRACKING_URI)
    storage = args.storage_path or "ray_results"
    if "://" not in storage:
        storage = str(Path(storage).resolve())
    from mlflow.tracking import MlflowClient

    from study.tracking import get_or_create_experiment

    experiment_id = get_or_create_experiment(MlflowClient(tracking_uri), spec.name)
    start = time.monotonic()
    _init_ray(args)
    try:
        companions = None
        if "tune" in stages:
            try:
                companions = run_tune(spec, storage, tracking_uri, experiment_id, args.resume)
            except StageAlreadyDone as done:
                print(f"[tune] finished before (MLflow run {done}); using its best settings per p")
        if "threshold" in stages:
            if companions is None:
                companions = latest_tune_choice(tracking_uri, experiment_id)
            try:
                run_threshold(spec, storage, tracking_uri, experiment_id, args.resume, companions)
            except StageAlreadyDone as done:
                print(f"[threshold] finished before (MLflow run {done}); nothing to run")
            _report(spec, tracking_uri)
    except (KeyboardInterrupt, StudyInterrupted) as exc:
        print(f"\ninterrupted ({exc or 'Ctrl-C'}); continue with: python -m study.run {args.file} --resume"
              + (" --smoke" if args.smoke else ""), file=sys.stderr)
        return 130
    finally:
        import ray

        ray.shutdown()
    _summary(spec, tracking_uri, storage, time.monotonic() - start)
    return 0


def _report(spec: StudySpec, tracking_uri: str) -> None:
    """The threshold analysis (study.report) of the study's experiment."""
    from study.report import default_out_dir, write_report

    try:
        result = write_report(spec.name, tracking_uri, default_out_dir(spec.name))
    except ValueError as exc:  # ReportError / ThresholdError: the runs are kept; say why there is no report
        print(f"warning: no threshold report: {exc}", file=sys.stderr)
        return
    print(f"report: {result.report_path.resolve()} (p* per environment: {result.p_star})")


def _summary(spec: StudySpec, tracking_uri: str, storage: str, seconds: float) -> None:
    print(f"\nstudy '{spec.name}' finished in {seconds / 60:.1f} min")
    print(f"  MLflow: {tracking_uri} (experiment '{spec.name}')")
    print(f"  Tune results and checkpoints: {storage}")
    if tracking_uri.startswith("sqlite:///"):
        print(f"  look at it: mlflow ui --backend-store-uri {tracking_uri}   (then open http://127.0.0.1:5000)")
    else:
        print(f"  look at it: open the MLflow UI of {tracking_uri}")


if __name__ == "__main__":
    sys.exit(main())
