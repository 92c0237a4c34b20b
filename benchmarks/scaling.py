"""Scaling of PPO trials on real Ray Tune with MLflow logging, run by hand (not CI).

    python benchmarks/scaling.py                                   # CartPole-v1, Hopper-v5
    python benchmarks/scaling.py --envs CartPole-v1 --steps 4200   # a quick check that it runs

Per environment (paper preset, vanilla PPO, seed 0), measured in this run on a local Ray with
``--num-cpus`` CPUs (default 2) and one CPU per trial:

1. core: the standalone ``PPOTrainer`` on the trial's exact config, in a separate process, one torch
   thread (as a trial gets): env steps/s and the process's peak RSS;
2. one trial: ``PPOTrainable`` alone on Tune, with ``study.tracking.MlflowTrialLogger`` writing to a
   sqlite store in a temporary folder, with the report interval (``report_every_steps``) and checkpoint
   interval a study uses for the preset's full budget (so their cost per env step is a study's). Its
   rate is env steps over the trial's own wall time from its first ``step()`` to its last result
   (start-up of the Ray actor excluded); "Tune+MLflow cost" is 1 - trial rate / core rate, and the same
   in microseconds per env step. The machine's speed drifts by several % from one run to the next, so
   core and trial alternate ``--repeats`` times (core first, then trial first) and the cost is the
   median of the paired costs, with its quartiles. Each run starts once the machine is quiet (Ray
   starts idle workers after a Tune run, which takes a CPU for a second or two). "Between steps" is
   the share of the trial's time outside ``step()`` (Tune's round trips and checkpoints), measured
   inside the trial and so free of that drift;
3. two trials: two seeds at once; their aggregate rate over the window in which both ran, divided by
   the one-trial rate (ideal: 2 on 2 free cores).

Memory: a trial's peak RSS (VmHWM inside the trial's process, Ray's worker included) and the
peak, sampled once a second, of the RSS and PSS sums over this driver and all its descendant processes
(Ray's GCS, raylet and workers), i.e. the whole run. PSS counts shared library pages once.

Ray workers run at a lower CPU priority than other work, so the figures only mean something on an
otherwise idle machine; the script warns when the 1-minute load average is above 0.5.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("RAY_AUTH_MODE", "disabled")
# As study.run sets them: no CSV/JSON/TensorBoard loggers besides MLflow, no checkpoint-sync warning.
os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")
os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from ray import tune  # noqa: E402

from benchmarks.common import (MemorySampler, core_in_subprocess, load_line, load_warning,  # noqa: E402
                               wait_until_quiet)
from trainables.tune_trainable import PPOTrainable, resolve_config  # noqa: E402

DEFAULT_STEPS: dict[str, int] = {"CartPole-v1": 140_000, "Hopper-v5": 61_440}
"""Default budget per environment: about 10-15 s of training each on one core."""
EXPERIMENT = "scaling-benchmark"
"""MLflow experiment the trials log to (in a temporary sqlite store)."""


# -------------------------------------------------------------------------------------------- trials
def _peak_rss_mib() -> float:
    """The trial process's peak RSS, MiB: VmHWM on Linux, else ``getrusage`` (see common.peak_rss_mib).

    Defined here, not imported, because Ray ships this module's classes to the workers by value and
    ``benchmarks`` is not importable there.
    """
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class TimedTrainable(PPOTrainable):
    """PPOTrainable that adds wall-clock marks, its CPU time and its process's peak RSS to every result."""

    def setup(self, config: dict[str, Any]) -> None:
        super().setup(config)
        self._bench_start: float | None = None
        self._bench_cpu_start = 0.0
        self._bench_last_end = 0.0
        self._bench_outside = 0.0

    def step(self) -> dict[str, Any]:
        now = time.time()  # wall clock: comparable across the trials' processes
        if self._bench_start is None:
            self._bench_start = now
            self._bench_cpu_start = time.process_time()
        else:
            self._bench_outside += now - self._bench_last_end  # Tune's own work between two steps
        result = super().step()
        result["bench_start"] = self._bench_start
        result["bench_outside"] = self._bench_outside
        result["bench_cpu"] = time.process_time() - self._bench_cpu_start
        result["bench_peak_rss_mib"] = _peak_rss_mib()
        self._bench_last_end = result["bench_time"] = time.time()
        return result


@dataclass
class TrialTimeline:
    """Wall-clock marks of one trial: (time, env_steps) after each result, from its first step."""

    start: float = math.nan
    points: list[tuple[float, float]] = field(default_factory=list)
    peak_rss_mib: float = 0.0
    outside: float = 0.0
    """Seconds the trial's process spent between steps (Tune's result handling), up to its last result."""
    cpu: float = 0.0
    """CPU seconds of the trial's process from its first step to its last result."""

    @property
    def cpu_share(self) -> float:
        """CPU seconds per wall second of the trial's process (1.0: it had its core all the time)."""
        return self.cpu / (self.end - self.start)

    @property
    def outside_fraction(self) -> float:
        """Share of the trial's wall time spent outside ``step()``."""
        return self.outside / (self.end - self.start)

    @property
    def end(self) -> float:
        return self.points[-1][0]

    @property
    def steps(self) -> float:
        return self.points[-1][1]

    @property
    def rate(self) -> float:
        """Env steps per second over the trial's own run."""
        return self.steps / (self.end - self.start)

    def steps_at(self, t: float) -> float:
        """Env steps reached at time t, linearly interpolated between results."""
        times = [self.start] + [p[0] for p in self.points]
        steps = [0.0] + [p[1] for p in self.points]
        return float(np.interp(t, times, steps))


class TimelineRecorder(tune.Callback):
    """A Tune callback that records every trial's TrialTimeline in the driver."""

    def __init__(self) -> None:
        self.timelines: dict[str, TrialTimeline] = {}

    def on_trial_result(self, iteration: int, trials: list, trial: Any, result: dict, **info: Any) -> None:
        timeline = self.timelines.setdefault(trial.trial_id, TrialTimeline())
        timeline.start = float(result["bench_start"])
        timeline.points.append((float(result["bench_time"]), float(result["env_steps"])))
        timeline.peak_rss_mib = max(timeline.peak_rss_mib, result["bench_peak_rss_mib"])
        timeline.outside = float(result["bench_outside"])
        timeline.cpu = float(result["bench_cpu"])


def run_trials(params: dict[str, Any], seeds: list[int], name: str, storage: str,
               tracking_uri: str) -> tuple[list[TrialTimeline], float, float]:
    """One Tune run of ``len(seeds)`` concurrent trials with the MLflow logger.

    Returns the trials' timelines, the run's wall time and the driver's CPU seconds during it.
    """
    from mlflow.tracking import MlflowClient

    from study import names as N
    from study.run import checkpoint_every
    from study.tracking import MlflowTrialLogger, get_or_create_experiment, new_stage_run

    # A fresh store per run of this script: an experiment and a stage parent run as a study has them.
    client = MlflowClient(tracking_uri)
    experiment_id = get_or_create_experiment(client, EXPERIMENT)
    parent = new_stage_run(client, experiment_id, N.STAGE_TUNE, f"{storage}/{name}", {"benchmark": name})
    logger = MlflowTrialLogger(tracking_uri, experiment_id, parent, N.STAGE_TUNE)
    recorder = TimelineRecorder()
    config = resolve_config(params)
    # A benchmark budget is much smaller than a study's, so the checkpoint interval is that of a trial
    # with the preset's full budget (as study.run sets it), which keeps the checkpoint cost per env
    # step what a study pays.
    full_budget = resolve_config({k: v for k, v in params.items() if k != "total_steps"}).total_steps
    every = checkpoint_every(full_budget, config.rollout_steps, params.get("report_every_steps", 0))
    seed_space: Any = tune.grid_search(seeds) if len(seeds) > 1 else seeds[0]
    tuner = tune.Tuner(
        tune.with_resources(TimedTrainable, {"cpu": 1}),
        param_space={**params, "seed": seed_space},
        tune_config=tune.TuneConfig(num_samples=1, trial_dirname_creator=lambda trial: trial.trial_id),
        run_config=tune.RunConfig(
            name=name, storage_path=storage, verbose=0, callbacks=[logger, recorder],
            checkpoint_config=tune.CheckpointConfig(checkpoint_frequency=every, checkpoint_at_end=True,
                                                    num_to_keep=2)),
    )
    start, cpu_start = time.perf_counter(), time.process_time()
    results = tuner.fit()
    wall, driver_cpu = time.perf_counter() - start, time.process_time() - cpu_start
    client.set_terminated(parent, "FINISHED")
    errors = [str(r.error) for r in results if r.error is not None]
    if errors:
        raise RuntimeError(f"{name}: {len(errors)} trial(s) failed: {errors[0][-2000:]}")
    return list(recorder.timelines.values()), wall, driver_cpu


def concurrent_rate(timelines: list[TrialTimeline]) -> tuple[float, float]:
    """(aggregate env steps/s over the window in which every trial ran, window length in seconds)."""
    begin, finish = max(t.start for t in timelines), min(t.end for t in timelines)
    if finish <= begin:
        return math.nan, 0.0
    steps = sum(t.steps_at(finish) - t.steps_at(begin) for t in timelines)
    return steps / (finish - begin), finish - begin


# --------------------------------------------------------------------------------------------- main
@dataclass
class EnvResult:
    """Everything measured for one environment."""

    env_id: str
    steps: int
    report_every_steps: int
    cores: list[dict[str, float]]
    """The standalone core, once per repeat."""
    singles: list[TrialTimeline]
    """One trial alone, once per repeat (paired with the core of the same repeat)."""
    single_walls: list[float]
    single_driver_cpus: list[float]
    pair: list[TrialTimeline]
    pair_rate: float
    pair_window: float
    pair_wall: float
    peak_rss: float
    peak_pss: float

    @property
    def core_rates(self) -> list[float]:
        return [c["steps"] / c["seconds"] for c in self.cores]

    @property
    def core_rate(self) -> float:
        return float(np.median(self.core_rates))

    @property
    def single_rate(self) -> float:
        return float(np.median([t.rate for t in self.singles]))

    @property
    def costs(self) -> list[float]:
        """1 - trial rate / core rate of each repeat (the two measured back to back)."""
        return [1.0 - t.rate / c for t, c in zip(self.singles, self.core_rates)]

    @property
    def cost(self) -> float:
        """Tune+MLflow cost: the median over repeats of the paired cost."""
        return float(np.median(self.costs))

    @property
    def cost_quartiles(self) -> tuple[float, float]:
        """The 25th and 75th percentiles of the paired costs: how much the machine's speed moved."""
        low, high = np.percentile(self.costs, [25, 75])
        return float(low), float(high)

    @property
    def between_steps(self) -> float:
        """Median share of a trial's time spent outside ``step()``: Tune's round trips and checkpoints,
        measured inside the trial, so free of the drift between runs."""
        return float(np.median([t.outside_fraction for t in self.singles]))

    @property
    def median_single(self) -> TrialTimeline:
        """The repeat whose trial rate is the median (for the notes)."""
        return sorted(self.singles, key=lambda t: t.rate)[len(self.singles) // 2]


def study_report_steps(env_id: str) -> int:
    """The study's default report interval for the preset's full budget."""
    from study.spec import default_report_steps

    return default_report_steps(resolve_config({"env_id": env_id}).total_steps)


def measure(env_id: str, steps: int, storage: str, tracking_uri: str, report_every_steps: int,
            repeats: int) -> EnvResult:
    params: dict[str, Any] = {"env_id": env_id, "total_steps": steps, "seed": 0,
                              "report_every_steps": report_every_steps}
    config = resolve_config(params).to_dict()  # report_every_steps is the trainable's only
    cores, singles, walls, driver_cpus = [], [], [], []
    with MemorySampler() as memory:
        for i in range(repeats):
            # Core first in even repeats, trial first in odd ones: a drift of the machine's speed over
            # the run then favours neither side.
            for part in ("core", "trial") if i % 2 == 0 else ("trial", "core"):
                wait_until_quiet()  # Ray's worker start-ups after the previous run
                print(f"[{env_id}] repeat {i + 1}/{repeats}: {'core' if part == 'core' else 'one Tune trial'} ...",
                      flush=True)
                if part == "core":
                    cores.append(core_in_subprocess(config))
                    continue
                (single,), wall, driver_cpu = run_trials(params, [0], f"{env_id}-single-{i}", storage,
                                                         tracking_uri)
                singles.append(single)
                walls.append(wall)
                driver_cpus.append(driver_cpu)
        print(f"[{env_id}] two concurrent Tune trials ...", flush=True)
        wait_until_quiet()
        pair, pair_wall, _ = run_trials(params, [0, 1], f"{env_id}-pair", storage, tracking_uri)
    pair_rate, window = concurrent_rate(pair)
    return EnvResult(env_id, steps, report_every_steps, cores, singles, walls, driver_cpus, pair, pair_rate,
                     window, pair_wall, memory.peak_rss, memory.peak_pss)


def _fmt(value: float, spec: str) -> str:
    return "n/a" if math.isnan(value) else format(value, spec)


def report(results: list[EnvResult]) -> str:
    lines = ["| env | steps/trial | steps/report | core steps/s | 1 trial steps/s | Tune+MLflow cost, median "
             "[quartiles] | of it between steps | cost us/step | 2 trials aggregate steps/s | 2 trials / 1 trial | "
             "trial peak RSS MiB | core peak RSS MiB | run peak RSS / PSS MiB |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        cost_us = 1e6 * (1.0 / r.single_rate - 1.0 / r.core_rate)
        trial_rss = max(t.peak_rss_mib for t in r.singles + r.pair)
        core_rss = max(c["peak_rss_mib"] for c in r.cores)
        low, high = r.cost_quartiles
        lines.append(
            f"| {r.env_id} | {r.steps} | {r.report_every_steps} | {r.core_rate:.0f} | {r.single_rate:.0f} | "
            f"{100 * r.cost:.1f}% [{100 * low:.1f}, {100 * high:.1f}] | {100 * r.between_steps:.1f}% | "
            f"{cost_us:.1f} | {_fmt(r.pair_rate, '.0f')} | "
            f"{_fmt(r.pair_rate / r.single_rate, '.2f')} | {trial_rss:.0f} | {core_rss:.0f} | "
            f"{r.peak_rss:.0f} / {r.peak_pss:.0f} |")
    notes = []
    for r in results:
        single = r.median_single
        i = r.singles.index(single)
        own = ", ".join(f"{t.end - t.start:.1f}s" for t in r.pair)
        in_step = single.steps / (single.end - single.start - single.outside)
        pair_cpu = ", ".join(f"{100 * t.cpu_share:.0f}%" for t in r.pair)
        own_time = single.end - single.start
        driver = 100 * r.single_driver_cpus[i] / r.single_walls[i]
        notes.append(
            f"{r.env_id}: paired costs {', '.join(f'{100 * c:.1f}%' for c in r.costs)}; core "
            f"{', '.join(f'{c:.0f}' for c in r.core_rates)} steps/s over the repeats. "
            f"Median trial: {own_time:.1f}s from its first step ({r.single_walls[i]:.1f}s of Tune incl. "
            f"start-up), {len(single.points)} reports, {100 * single.outside_fraction:.1f}% of it between "
            f"steps (Tune's result round trip), {in_step:.0f} steps/s inside step(), its process at "
            f"{100 * single.cpu_share:.0f}% of a core and the driver at {driver:.0f}%. Two trials: together "
            f"for {r.pair_window:.1f}s of their {own} ({r.pair_wall:.1f}s of Tune), their processes at "
            f"{pair_cpu} of a core.")
    return "\n".join(lines + [""] + notes)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(DEFAULT_STEPS),
                        help="environments, paper preset p=1 (default: CartPole-v1 Hopper-v5)")
    parser.add_argument("--steps", type=int, default=None,
                        help="env-step budget per trial (default: " +
                             ", ".join(f"{k} {v}" for k, v in DEFAULT_STEPS.items()) + ")")
    parser.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray (default 2)")
    parser.add_argument("--report-every-steps", type=int, default=None,
                        help="the trainable's report_every_steps (0: a Tune report per update; default: "
                             "what a study uses for the preset's full budget, budget/50)")
    parser.add_argument("--repeats", type=int, default=9,
                        help="core and one-trial runs, alternated; the cost is the median (default 9)")
    parser.add_argument("--settle-seconds", type=float, default=5.0,
                        help="wait this long after starting Ray before measuring (default 5)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    warning = load_warning(note=" (and Ray workers run at a lower priority than the other work)")
    if warning:
        print(warning)
    print(f"at start: {load_line()}; {os.cpu_count()} CPUs, local Ray with {args.num_cpus}; "
          f"{args.repeats} repeat(s)")

    import logging

    import ray

    # With Tune's file loggers off (as in study.run), Tune warns that it cannot read result files back.
    logging.getLogger("ray.tune").setLevel(logging.ERROR)
    results: list[EnvResult] = []
    with tempfile.TemporaryDirectory(prefix="scaling-") as tmp:
        tracking_uri = f"sqlite:///{tmp}/mlflow.db"
        # Create the MLflow store first: its schema migration takes seconds of driver CPU and would
        # otherwise land on the first measured trial.
        from mlflow.tracking import MlflowClient

        MlflowClient(tracking_uri).create_experiment(EXPERIMENT)
        ray.init(num_cpus=args.num_cpus, include_dashboard=False, logging_level="WARNING",
                 log_to_driver=False)
        # Ray pre-starts idle workers at init; let them finish importing before anything is timed.
        time.sleep(args.settle_seconds)
        try:
            for env_id in args.envs:
                steps = args.steps or DEFAULT_STEPS.get(env_id, 50_000)
                report_steps = (study_report_steps(env_id) if args.report_every_steps is None
                                else args.report_every_steps)
                results.append(measure(env_id, steps, str(Path(tmp) / "ray_results"), tracking_uri,
                                       report_steps, args.repeats))
        finally:
            ray.shutdown()
    print()
    print(report(results))
    print(f"at end: {load_line()}")
    if args.json:
        args.json.write_text(json.dumps([{
            "env_id": r.env_id, "steps": r.steps, "report_every_steps": r.report_every_steps,
            "core_sps": r.core_rate, "trial_sps": r.single_rate, "tune_mlflow_cost": r.cost,
            "tune_mlflow_cost_per_repeat": r.costs, "between_steps_share": r.between_steps,
            "pair_aggregate_sps": r.pair_rate, "pair_window_s": r.pair_window,
            "trial_peak_rss_mib": max(t.peak_rss_mib for t in r.singles + r.pair),
            "core_peak_rss_mib": max(c["peak_rss_mib"] for c in r.cores), "run_peak_rss_mib": r.peak_rss,
            "run_peak_pss_mib": r.peak_pss} for r in results], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
