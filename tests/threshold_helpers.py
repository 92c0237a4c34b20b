"""Synthetic threshold studies whose answer is known by construction (shared by the test_threshold_* files).

Every run has the six stability metrics and return_mean over T updates of 1000 env steps:

- kl, entropy, explained_variance, value_bias, critic_loss: level 1 - 0.5 x ramp (a slow trend) + a
  per-seed offset (SD ``offset_sd``) + white noise (SD ``noise_sd``, varying 2% across seeds);
- kl_after: the same series as kl (the analysis judges kl_after by default);
- return_mean: 50 + the same kind of noise (value_bias margin 0.05 x 50 = 2.5);
- eval_return: an evaluation every ``EVAL_EVERY`` updates, a learning curve rising linearly from 0 to
  100 over the first 40% of training, then flat, times (1 - return_drop(p)), plus a per-seed offset
  (SD return_sd x 100) and evaluation noise (SD 2).

With the default margins (random return 0, 1 action dimension) and small noise every criterion is
far inside its margin.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from analysis.margins import EnvFacts
from analysis import History, RunKey, SeedRun
from trainables.ppo.metrics import (
    CRITIC_LOSS, ENTROPY, EVAL_RETURN, EXPLAINED_VARIANCE, KL, KL_AFTER, RETURN_MEAN, STABILITY_METRICS, VALUE_BIAS,
)

ENV = "Synth-v0"
FACTS = {ENV: EnvFacts(random_return=0.0, action_dims=1)}
PS = (1.0, 0.9, 0.8, 0.75, 0.7, 0.65, 0.5)
T = 400
"""Updates per run (tail window 200 values: enough for variability criteria to settle)."""
STEP = 1000.0
EVAL_EVERY = 5
LEVEL_METRICS = tuple(m for m in STABILITY_METRICS if m != EVAL_RETURN)


def zero(p: float) -> float:
    return 0.0


def one(p: float) -> float:
    return 1.0


def eval_curve(steps: np.ndarray, budget: float) -> np.ndarray:
    """0 -> 100 linearly over the first 40% of training, then 100."""
    return 100.0 * np.minimum(steps / (0.4 * budget), 1.0)


def synthetic_runs(
    seed: int,
    *,
    ps: tuple[float, ...] = PS,
    n_seeds: int = 5,
    offset_sd: float = 0.005,
    noise_sd: float = 0.02,
    return_sd: float = 0.01,
    entropy_drift: Callable[[float], float] = zero,
    noise_factor: Callable[[float], float] = one,
    noisy_metric: str = KL,
    level_shift: Callable[[float], float] = zero,
    return_drop: Callable[[float], float] = zero,
    env_id: str = ENV,
    n_updates: int = T,
) -> dict[RunKey, SeedRun]:
    """A whole study: ps x n_seeds runs. entropy_drift(p): entropy gains a ramp reaching that value at
    the end; noise_factor(p) multiplies noisy_metric's noise SD; level_shift(p) shifts every non-return
    metric's level; return_drop(p): fraction of the return lost."""
    rng = np.random.default_rng(seed)
    steps = np.arange(1, n_updates + 1) * STEP
    budget = float(steps[-1])
    ramp = np.linspace(0.0, 1.0, n_updates)
    eval_steps = steps[EVAL_EVERY - 1::EVAL_EVERY]
    runs: dict[RunKey, SeedRun] = {}
    for p in ps:
        for s in range(n_seeds):
            h: dict[str, History] = {}
            for metric in LEVEL_METRICS:
                sd = noise_sd * (1.0 + 0.02 * rng.normal()) * (noise_factor(p) if metric == noisy_metric else 1.0)
                values = 1.0 - 0.5 * ramp + rng.normal(0.0, offset_sd) + level_shift(p) + rng.normal(0.0, sd, n_updates)
                if metric == ENTROPY:
                    values = values + entropy_drift(p) * ramp
                h[metric] = History(steps, values)
            h[KL_AFTER] = h[KL]  # the KL the analysis judges by default: here the same series
            h[RETURN_MEAN] = History(steps, 50.0 + rng.normal(0.0, 1.0, n_updates))
            curve = eval_curve(eval_steps, budget) * (1.0 - return_drop(p))
            h[EVAL_RETURN] = History(eval_steps, curve + rng.normal(0.0, return_sd * 100.0)
                                     + rng.normal(0.0, 2.0, eval_steps.size))
            runs[RunKey(env_id, p, s)] = SeedRun(h)
    return runs


__all__ = ["CRITIC_LOSS", "ENTROPY", "ENV", "EVAL_RETURN", "EXPLAINED_VARIANCE", "FACTS", "KL", "PS", "T",
           "VALUE_BIAS", "eval_curve", "synthetic_runs"]
