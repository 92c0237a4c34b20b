"""The Ray Tune trainable around the learner: trial params in, per-seed metrics and checkpoints out.

The only trainable code that imports Ray; config resolution is ``trainables.trial_config`` and the
learner ``trainables.ppo.learner`` (both Ray-free). A trial trains the seeds of one configuration together
(``seeds`` in its params, or one ``seed``) and reports every ``report_every_steps`` env steps, in whole
PPO updates. A result holds:

- ``env_steps``: env steps each seed has collected (all seeds step in lockstep);
- ``eval_return``: the seed mean of each seed's latest evaluation (seeds that diverged left out);
- ``score``: what ASHA and the searcher rank by: ``eval_return``, or -inf once a seed diverged (a
  config that diverges is the worst score; NaN would be invisible to ASHA, whose ``score < cutoff`` is
  False for NaN);
- ``history``: ``{"<seed>": [row, ...]}``, every update's row of every seed since the previous report
  (docs/metrics.md rows); after a restore, the first result also repeats every row the checkpoint holds,
  so that a logger which lost rows (a killed driver) can fill the gap: rows are keyed by env_steps, and
  a logger writes each (seed, env_steps) once;
- ``divergence``: ``{"<seed>": {update, env_steps, metric, value}}`` of the seeds that diverged so far;
- ``done``: the learner finished (every seed reached the budget or diverged), or a seed diverged in a
  trial with ``stop_on_divergence``;
- ``step_started`` / ``step_ended``: wall-clock times (``time.time()``) of the report's ``step()``, and
  ``peak_rss_mib``: the trial process's peak memory. Their gaps are Tune's own time per report; the
  scaling benchmark reads them from Tune's result files.

Why batch updates per report: a Tune iteration is a round trip through the driver (result processing,
callbacks, the MLflow logger), a cost per report that does not shrink with the update; several updates
per report spread it. ``benchmarks/scaling.py`` measures the share of a trial's time spent between
steps at the study's report interval. The batch is a fixed number of updates, not a duration, so a
trial's reports, and so ASHA's decisions and checkpoints, do not depend on timing.

Threads: a trial uses as many threads as the CPUs it holds (``cpus_per_trial``): torch's (the torch
learner) and the BLAS calls of the seed-batched learner, whose ``threads`` argument it sets on every
iteration (1 by default, one CPU per trial).
"""

from __future__ import annotations

import math
import pickle
import resource
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ray import tune
from threadpoolctl import threadpool_limits

from trainables.ppo.metrics import ENV_STEPS
from trainables.trial_config import (DIVERGENCE, HISTORY, HISTORY_FILE, SCORE, STATE_FILE, split_params,
                                     trial_configs, updates_per_report)


def peak_rss_mib() -> float:
    """This process's peak RSS in MiB (VmHWM on Linux; ``getrusage``'s ru_maxrss elsewhere)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


if TYPE_CHECKING:
    from trainables.ppo.learner import Learner

# torch and the learners are imported where a trial first needs them (in the Ray worker), not with this
# module: the study's driver imports it to hand the class to Tune and never trains, and torch's import
# costs it about 2 CPU-seconds and 300 MiB at every study start.


class PPOTrainable(tune.Trainable):
    """Runs PPO updates of S seeds per Tune iteration; saves and restores the learner and the rows."""

    def setup(self, config: dict[str, Any]) -> None:
        self._build(config)

    def reset_config(self, new_config: dict[str, Any]) -> bool:
        """Reuse this actor for another trial (Tune's ``reuse_actors``): no new process, no re-import."""
        self.learner.close()
        self._build(new_config)
        return True

    def _build(self, config: dict[str, Any]) -> None:
        # Unknown keys raise here, which fails the trial with the message naming the key.
        self.configs = trial_configs(config)
        _, self.settings = split_params(config)
        self.seeds = [c.seed for c in self.configs]
        self.updates_per_report = updates_per_report(self.settings.report_every_steps,
                                                     self.configs[0].rollout_steps)
        cpus = 1
        resources = getattr(self, "trial_resources", None)
        if resources is not None:
            cpus = max(1, int(math.floor(resources.required_resources.get("CPU", 1))))
        # One thread per CPU the trial holds, so that concurrent trials neither oversubscribe cores nor
        # leave a reserved one idle: torch's and the process-wide BLAS limit (kept for the worker's life)
        # for the torch learner, and the seed-batched learner's own limit, which it sets around every
        # iteration (make_learner's threads).
        import torch

        from trainables.ppo.learner import make_learner

        torch.set_num_threads(cpus)
        threadpool_limits(limits=cpus, user_api="blas")
        self.learner: Learner = make_learner(self.configs, threads=cpus, env_factory=self.settings.env_factory())
        self.rows: list[list[dict[str, float]]] = [[] for _ in self.seeds]
        self._replay = False

    def step(self) -> dict[str, Any]:
        started = time.time()  # wall clock: comparable across the trials' processes
        learner = self.learner
        start = [len(r) for r in self.rows]
        if self._replay:  # first report after a restore: repeat every row the checkpoint held
            start = [0] * len(self.rows)
            self._replay = False
        updates = 0
        while not learner.done and updates < self.updates_per_report and not self._stopped_by_divergence():
            for rows, row in zip(self.rows, learner.train_iteration()):
                if row is not None:
                    rows.append(row)
            updates += 1
        divergence = {str(seed): asdict(d) for seed, d in zip(self.seeds, learner.divergence) if d is not None}
        evals = [e for e, d in zip(learner.last_eval_return, learner.divergence) if d is None]
        eval_return = sum(evals) / len(evals) if evals else -math.inf
        return {
            ENV_STEPS: float(learner.env_steps),
            "eval_return": eval_return,
            SCORE: -math.inf if divergence else eval_return,
            HISTORY: {str(seed): rows[s:] for seed, rows, s in zip(self.seeds, self.rows, start)},
            DIVERGENCE: divergence,
            "done": learner.done or self._stopped_by_divergence(),
            "step_started": started, "step_ended": time.time(), "peak_rss_mib": peak_rss_mib(),
        }

    def _stopped_by_divergence(self) -> bool:
        return self.settings.stop_on_divergence and any(d is not None for d in self.learner.divergence)

    def save_checkpoint(self, checkpoint_dir: str) -> None:
        import torch

        torch.save(self.learner.state_dict(), Path(checkpoint_dir) / STATE_FILE)
        with open(Path(checkpoint_dir) / HISTORY_FILE, "wb") as handle:
            pickle.dump(self.rows, handle)

    def load_checkpoint(self, checkpoint: str | dict | None) -> None:
        import torch

        state = torch.load(Path(str(checkpoint)) / STATE_FILE, weights_only=False)
        self.learner.load_state_dict(state)
        with open(Path(str(checkpoint)) / HISTORY_FILE, "rb") as handle:
            self.rows = pickle.load(handle)
        self._replay = True

    def cleanup(self) -> None:
        self.learner.close()
