"""Console progress of a stage: a status line at a steady interval and a line per ended trial.

A Tune callback in the driver, off the trials' hot path: it reads the trials' last results, which Tune
already holds. The status line says trials done / running / pending, env steps done of the stage's
total, the best seed-mean eval_return so far, the elapsed time and an ETA from the rate measured in this
session (env steps trained since the session started / its wall time). Tune 2.60 calls
``on_step_end`` after every step of its control loop; the line is printed when ``every`` seconds have
passed since the last one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

from ray import tune

from study.spec import steps_text


def duration_text(seconds: float) -> str:
    """42 -> '42 s', 600 -> '10 min', 9000 -> '2.5 h'."""
    if not math.isfinite(seconds):
        return "?"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class StageProgress(tune.Callback):
    """Status lines of one Tune run of a stage.

    ``total_steps``: env steps of the whole run if no trial stops early, summed over every trial's
    seeds; ``trials``: how many it runs; ``describe(trial)``: the short text of what a trial varies, for
    its end line. Env steps count every seed (a trial of 5 seeds at 10k steps has done 50k).
    """

    def __init__(self, stage: str, trials: int, total_steps: int, describe: Callable[[Any], str],
                 every: float = 30.0, printer: Callable[[str], None] = print) -> None:
        self.stage, self.trials, self.total_steps = stage, trials, total_steps
        self.describe, self.every, self.printer = describe, every, printer
        self._best = -math.inf  # the best seed-mean eval_return any trial reported: it never goes down
        self._start_session()

    def _start_session(self) -> None:
        self._start = time.monotonic()
        self._last_line = self._start
        self._start_steps: float | None = None
        self._ended: set[str] = set()  # Tune calls the trial-end hooks before it marks the trial ended

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["printer"] = None  # print is restored below: a bound stream cannot be pickled
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.printer = self.printer or print
        self._start_session()  # a resumed study measures its own rate and elapsed time

    @staticmethod
    def _steps(trial: Any) -> float:
        seeds = len(trial.config.get("seeds") or [0])
        return seeds * float((trial.last_result or {}).get("env_steps", 0.0))

    def status_line(self, trials: Sequence[Any]) -> str:
        """The status text for these trials, now."""
        now = time.monotonic()
        done = sum(1 for t in trials if t.status in ("TERMINATED", "ERROR") or t.trial_id in self._ended)
        running = sum(1 for t in trials if t.status == "RUNNING" and t.trial_id not in self._ended)
        pending = self.trials - done - running
        steps = sum(self._steps(t) for t in trials)
        if self._start_steps is None:
            self._start_steps = steps
        evals = [(t.last_result or {}).get("eval_return") for t in trials]
        finite = [e for e in evals if e is not None and math.isfinite(e)]
        self._best = max([getattr(self, "_best", -math.inf), *finite])
        best = f"{self._best:.2f}" if math.isfinite(self._best) else "none yet (no evaluation reported)"
        elapsed = now - self._start
        rate = (steps - self._start_steps) / elapsed if elapsed > 0 else 0.0
        # every trial done: nothing remains, even where ASHA stopped trials short of the budget
        remaining = max(0.0, self.total_steps - steps) if running or pending > 0 else 0.0
        eta = remaining / rate if rate > 0 else math.inf
        return (f"[{self.stage}] trials {done} done / {running} running / {max(0, pending)} pending; "
                f"env steps {steps_text(steps)} of {steps_text(self.total_steps)} "
                f"({100 * steps / max(1, self.total_steps):.0f}%); best seed-mean eval_return {best}; "
                f"elapsed {duration_text(elapsed)}; ETA {duration_text(eta) if remaining else '0 s'}")

    def on_step_end(self, iteration: int, trials: list, **info: Any) -> None:
        if self._start_steps is None:
            self._start_steps = sum(self._steps(t) for t in trials)
        if time.monotonic() - self._last_line >= self.every:
            self._last_line = time.monotonic()
            self.printer(self.status_line(trials))

    def _trial_line(self, trial: Any, how: str, trials: Sequence[Any]) -> None:
        self._ended.add(trial.trial_id)
        last = trial.last_result or {}
        eval_return = last.get("eval_return")
        shown = ("none (no evaluation reported)" if eval_return is None or not math.isfinite(eval_return)
                 else f"{eval_return:.2f}")
        at = float(last.get("env_steps", 0.0))
        self.printer(f"[{self.stage}] trial {trial.trial_id} {how}: {self.describe(trial)} -> seed-mean "
                     f"eval_return {shown} at {steps_text(at)} steps")
        self.printer(self.status_line(trials))

    def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        last = trial.last_result or {}
        how = "diverged" if last.get("divergence") else "ended"
        self._trial_line(trial, how, trials)

    def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._trial_line(trial, "failed", trials)

    def on_trial_recover(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self.printer(f"[{self.stage}] trial {trial.trial_id} lost its process; retrying from its last checkpoint")
