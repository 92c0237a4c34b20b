"""What running as a study costs: real study commands against the learner alone, run by hand (not CI).

    python benchmarks/scaling.py                                   # CartPole-v1, Hopper-v5, 5 repeats
    python benchmarks/scaling.py --envs CartPole-v1 --steps 14000 --repeats 1   # a quick check that it runs

Per environment (paper preset, p = 1, ``--seeds-per-trial`` seeds per trial, default the study default),
measured in this run on this machine:

1. core: the learner a trial uses (``trainables.ppo.learner.make_learner``) on the trial's exact
   configs, in a fresh process, one thread: env steps/s (summed over the trial's seeds) and peak RSS;
2. one trial: a real study, ``python -m study.run FILE --stage threshold`` in a subprocess (its own
   local Ray with ``--num-cpus``, MLflow in a temporary sqlite store, Tune storage in a temporary
   folder), whose threshold stage is one trial: the study's own code path, report and checkpoint
   intervals, JSON logger, MLflow logging and reconciliation. The trial's rate is its env steps over
   its own wall time from the start of its first ``step()`` to the end of its last (start-up
   excluded), read from Tune's result file of the trial (``step_started`` / ``step_ended`` of every
   report); "study cost" = 1 - trial rate / core rate; "between steps" = the share of that time
   outside ``step()`` (Tune's round trip per report and checkpoints), measured inside the trial and so
   free of the machine's drift. Core and study alternate ``--repeats`` times (core first in even
   repeats) and the cost is the median of the paired costs, with its quartiles;
3. two trials: a study of two trials at once (seeds 0.. and the next ones); their aggregate rate over
   the window in which both ran, over the one-trial rate (2 is perfect scaling on two free cores).

Memory: a trial's peak RSS (its result's ``peak_rss_mib``), the core's, and the peak RSS and PSS sums over
the whole study command's process tree (driver, GCS, raylet, workers), sampled twice a second.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import (MemorySampler, core_in_subprocess, load_line, load_warning,  # noqa: E402
                               wait_until_quiet)
from study.spec import DEFAULT_SEEDS_PER_TRIAL, default_report_steps  # noqa: E402
from trainables.trial_config import trial_configs  # noqa: E402

DEFAULT_STEPS: dict[str, int] = {"CartPole-v1": 140_000, "Hopper-v5": 61_440}
"""Default budget per environment and seed."""


@dataclass
class Timeline:
    """One trial from its result file: (step start, step end, env steps) per report, and its peak RSS."""

    reports: list[tuple[float, float, float]]
    seeds: int
    peak_rss_mib: float

    @property
    def start(self) -> float:
        return self.reports[0][0]

    @property
    def end(self) -> float:
        return self.reports[-1][1]

    @property
    def rate(self) -> float:
        """Env steps per second, summed over the trial's seeds, over its own run."""
        return self.seeds * self.reports[-1][2] / (self.end - self.start)

    @property
    def outside_fraction(self) -> float:
        """Share of the trial's time outside ``step()``."""
        inside = sum(end - start for start, end, _ in self.reports)
        return 1.0 - inside / (self.end - self.start)

    def steps_at(self, t: float) -> float:
        """Summed env steps reached at time t, interpolated between reports."""
        times = [self.start] + [end for _, end, _ in self.reports]
        steps = [0.0] + [self.seeds * s for _, _, s in self.reports]
        return float(np.interp(t, times, steps))


def study_file(folder: Path, env_id: str, steps: int, seeds: list[int], per_trial: int) -> Path:
    """A threshold-only study of p = 1 with these seeds, the preset's report interval for its full budget."""
    full = trial_configs({"env_id": env_id})[0].total_steps
    path = folder / f"scaling_{len(seeds)}.py"
    path.write_text("STUDY = " + repr({
        "name": f"scaling-{env_id.lower()}-{len(seeds)}", "env_id": env_id, "seeds_per_trial": per_trial,
        "report_every_steps": default_report_steps(full),
        "threshold": {"p_grid": [1.0], "seeds": seeds, "budget_steps": steps}}) + "\n")
    return path


def run_study(path: Path, folder: Path, num_cpus: int) -> tuple[list[Timeline], MemorySampler]:
    """The study command on ``path``; the trials' timelines and the memory of its process tree."""
    storage = folder / "ray_results"
    command = [sys.executable, "-m", "study.run", str(path), "--stage", "threshold", "--num-cpus", str(num_cpus),
               "--tracking-uri", f"sqlite:///{folder / 'mlflow.db'}", "--storage-path", str(storage)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(command, cwd=folder, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    with MemorySampler(interval=0.5, root=proc.pid) as memory:
        out, _ = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"the study {path.name} exited with {proc.returncode}:\n{out[-3000:]}")
    timelines = []
    for result_file in sorted(storage.glob("*/threshold-*/*/result.json")):
        reports, seeds, rss = [], 1, 0.0
        for line in result_file.read_text().splitlines():
            result = json.loads(line)
            reports.append((result["step_started"], result["step_ended"], result["env_steps"]))
            seeds = len(result.get("history") or {}) or seeds
            rss = max(rss, result["peak_rss_mib"])
        timelines.append(Timeline(reports, seeds, rss))
    return timelines, memory


def concurrent_rate(timelines: list[Timeline]) -> tuple[float, float]:
    """(aggregate env steps/s over the window in which every trial ran, window length in seconds)."""
    begin, finish = max(t.start for t in timelines), min(t.end for t in timelines)
    if finish <= begin:
        return math.nan, 0.0
    return sum(t.steps_at(finish) - t.steps_at(begin) for t in timelines) / (finish - begin), finish - begin


def measure(env_id: str, steps: int, per_trial: int, repeats: int, num_cpus: int) -> dict[str, Any]:
    seeds = list(range(per_trial))
    configs = [c.to_dict() for c in trial_configs({"env_id": env_id, "total_steps": steps, "seeds": seeds})]
    cores, singles, runs = [], [], []
    with tempfile.TemporaryDirectory(prefix="scaling-") as tmp:
        for i in range(repeats):
            for part in ("core", "study") if i % 2 == 0 else ("study", "core"):
                wait_until_quiet()  # Ray's worker start-ups of the previous study
                print(f"[{env_id}] repeat {i + 1}/{repeats}: {part} ...", flush=True)
                if part == "core":
                    cores.append(core_in_subprocess(configs))
                    continue
                folder = Path(tmp) / f"single-{i}"
                folder.mkdir()
                (single,), memory = run_study(study_file(folder, env_id, steps, seeds, per_trial), folder, num_cpus)
                singles.append(single)
                runs.append(memory)
        print(f"[{env_id}] two trials at once ...", flush=True)
        wait_until_quiet()
        folder = Path(tmp) / "pair"
        folder.mkdir()
        pair, pair_memory = run_study(study_file(folder, env_id, steps, list(range(2 * per_trial)), per_trial),
                                      folder, num_cpus)
    core_rates = [c["steps"] / c["seconds"] for c in cores]
    costs = [1.0 - t.rate / c for t, c in zip(singles, core_rates)]
    single_rate = float(np.median([t.rate for t in singles]))
    pair_rate, window = concurrent_rate(pair)
    return {
        "env_id": env_id, "steps_per_seed": steps, "seeds_per_trial": per_trial,
        "core_sps": float(np.median(core_rates)), "trial_sps": single_rate,
        "cost": float(np.median(costs)), "cost_quartiles": [float(q) for q in np.percentile(costs, [25, 75])],
        "costs": costs, "between_steps": float(np.median([t.outside_fraction for t in singles])),
        "pair_sps": pair_rate, "pair_window_s": window, "pair_over_single": pair_rate / single_rate,
        "trial_peak_rss_mib": max(t.peak_rss_mib for t in singles + pair),
        "core_peak_rss_mib": max(c["peak_rss_mib"] for c in cores),
        "run_peak_rss_mib": max(m.peak_rss for m in [*runs, pair_memory]),
        "run_peak_pss_mib": max(m.peak_pss for m in [*runs, pair_memory]),
    }


def table(results: list[dict[str, Any]]) -> str:
    lines = ["| env | seeds/trial x steps | core steps/s | 1 trial steps/s | study cost, median [quartiles] | "
             "of it between steps | 2 trials / 1 trial | trial / core peak RSS MiB | study peak RSS / PSS MiB |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        low, high = r["cost_quartiles"]
        lines.append(
            f"| {r['env_id']} | {r['seeds_per_trial']} x {r['steps_per_seed']} | {r['core_sps']:.0f} | "
            f"{r['trial_sps']:.0f} | {100 * r['cost']:.1f}% [{100 * low:.1f}, {100 * high:.1f}] | "
            f"{100 * r['between_steps']:.1f}% | {r['pair_over_single']:.2f} | "
            f"{r['trial_peak_rss_mib']:.0f} / {r['core_peak_rss_mib']:.0f} | "
            f"{r['run_peak_rss_mib']:.0f} / {r['run_peak_pss_mib']:.0f} |")
    notes = [f"{r['env_id']}: paired costs {', '.join(f'{100 * c:.1f}%' for c in r['costs'])}; the two trials "
             f"ran together for {r['pair_window_s']:.1f} s" for r in results]
    return "\n".join(lines + [""] + notes)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(DEFAULT_STEPS), help="environments (paper preset, p=1)")
    parser.add_argument("--steps", type=int, default=None, help="env steps per seed (default: "
                        + ", ".join(f"{k} {v}" for k, v in DEFAULT_STEPS.items()) + ")")
    parser.add_argument("--seeds-per-trial", type=int, default=DEFAULT_SEEDS_PER_TRIAL, metavar="S")
    parser.add_argument("--repeats", type=int, default=5, help="core and study runs, alternated (default 5)")
    parser.add_argument("--num-cpus", type=int, default=2, help="CPUs of each study's local Ray (default 2)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    warning = load_warning()
    if warning:
        print(warning)
    print(f"at start: {load_line()}; {os.cpu_count()} CPUs; {args.repeats} repeat(s)")
    results = [measure(env_id, args.steps or DEFAULT_STEPS.get(env_id, 50_000), args.seeds_per_trial,
                       args.repeats, args.num_cpus) for env_id in args.envs]
    print()
    print(table(results))
    print(f"at end: {load_line()}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
