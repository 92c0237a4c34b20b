"""Diverged seeds are outcomes: their final return is the random policy's, their windows what they reached."""

from __future__ import annotations

import json

import numpy as np
import pytest

from analysis.summary import analysis_summary
from analysis.margins import EnvFacts
from analysis import History, RunKey, SeedRun, ThresholdWarning, Verdict, analyse
from threshold_helpers import ENV, STEP, T, synthetic_runs
from trainables.ppo.metrics import EVAL_RETURN, KL

FACTS = {ENV: EnvFacts(random_return=-50.0, action_dims=1)}


def diverge(run: SeedRun, at_fraction: float) -> SeedRun:
    """The run as a learner leaves it when it diverges: histories end there, the last row non-finite."""
    cut = at_fraction * T * STEP
    histories = {}
    for metric, h in run.histories.items():
        keep = h.steps <= cut
        values = h.values[keep].copy()
        if values.size and metric == KL:
            values[-1] = np.nan  # the quantity that diverged, logged as it was
        histories[metric] = History(h.steps[keep], values)
    return SeedRun(histories, status="diverged")


def test_a_diverged_seed_counts_as_random_and_keeps_what_it_logged() -> None:
    runs = synthetic_runs(0, ps=(1.0, 0.9), n_seeds=5)
    key = RunKey(ENV, 0.9, 2)
    runs[key] = diverge(runs[key], 0.3)
    with pytest.warns(ThresholdWarning) as caught:
        result = analyse(runs, FACTS)
    messages = [str(w.message) for w in caught]
    assert any("p=0.9 seed=2 diverged at 120000 env_steps: final return counted as the random-policy "
               "return -50" in m for m in messages), messages
    assert any("kl tail window: seeds without a value" in m and "p=0.9 seed=2: 0 (diverged before it)" in m
               for m in messages), messages
    env = result.envs[ENV]
    assert [(d.p, d.seed, d.last_env_steps) for d in env.diverged] == [(0.9, 2, 120_000.0)]
    ret = env.verdicts[(0.9, EVAL_RETURN)].deciding
    assert ret.n_p == 5  # the diverged seed is in, as a failure
    assert ret.estimate == pytest.approx((-50.0 - 100.0) / 5, abs=2.0)  # one of five seeds lost 150
    by_name = {c.name: c for c in env.verdicts[(0.9, KL)].criteria}
    assert by_name["level_tail"].n_p == 4  # it never reached the tail
    # It reached 120,000 of the learning window (to 145,000): its values count, the NaN row does not.
    assert by_name["level_learning"].n_p == 5
    summary = analysis_summary(result, "x")["envs"][ENV]
    assert summary["diverged"] == [{"p": 0.9, "seed": 2, "last_env_steps": 120_000.0}]
    json.dumps(summary, allow_nan=False)


def test_diverging_seeds_make_a_p_different_not_equivalent() -> None:
    runs = synthetic_runs(1, ps=(1.0, 0.75), n_seeds=10)
    for seed in (0, 1, 2, 3):
        runs[RunKey(ENV, 0.75, seed)] = diverge(runs[RunKey(ENV, 0.75, seed)], 0.6)
    with pytest.warns(ThresholdWarning):
        env = analyse(runs, FACTS).envs[ENV]
    ret = env.verdicts[(0.75, EVAL_RETURN)]
    assert ret.verdict is not Verdict.EQUIVALENT
    assert ret.estimate == pytest.approx(-0.4 * 150.0, abs=3.0)
    assert env.p_star == 1.0 and env.stop_metric == EVAL_RETURN
