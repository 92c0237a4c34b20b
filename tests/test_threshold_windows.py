"""The tail and learning windows, values missing from a window, and the value_bias and kl rules."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from analysis import History, RunKey, SeedRun, Span, ThresholdWarning, Verdict, Windows, analyse, open_p
from analysis.criteria import seed_mean_curve, window_values
from analysis.margins import Margins
from threshold_helpers import ENV, FACTS, STEP, T, eval_curve, synthetic_runs
from trainables.ppo.metrics import EVAL_RETURN, EXPLAINED_VARIANCE, KL, KL_AFTER, RETURN_MEAN, VALUE_BIAS

# pytest.warns re-issues the notes it did not match; they are expected here, not news.
pytestmark = pytest.mark.filterwarnings("ignore::analysis.model.ThresholdWarning")


def quiet(runs: dict[RunKey, SeedRun], **kwargs: object):  # type: ignore[no-untyped-def]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        return analyse(runs, FACTS, **kwargs).envs[ENV]  # type: ignore[arg-type]


def replace(runs: dict[RunKey, SeedRun], key: RunKey, metric: str, history: History | None) -> None:
    histories = dict(runs[key].histories)
    if history is None:
        histories.pop(metric)
    else:
        histories[metric] = history
    runs[key] = SeedRun(histories, runs[key].status)


def test_learning_window_ends_where_the_baseline_curve_reaches_90_percent_of_its_gap() -> None:
    runs = synthetic_runs(0, ps=(1.0, 0.9), n_seeds=4)
    steps = runs[RunKey(ENV, 1.0, 0)].histories[EVAL_RETURN].steps
    budget = T * STEP
    for key in runs:  # noise-free evaluations: the curve is exactly 0 -> 100 over 40% of training
        replace(runs, key, EVAL_RETURN, History(steps, eval_curve(steps, budget)))
    env = quiet(runs)
    # Final return 100 over random 0: target 90, reached at 0.9 x 0.4 x budget = 144,000, so the first
    # evaluation at or after it (every 5,000 steps) is 145,000.
    assert env.learning_target == pytest.approx(90.0)
    assert env.windows["learning"] == (0.0, 145_000.0)
    assert env.windows["tail"] == (0.5 * budget, budget)
    assert env.windows["final"] == (0.8 * budget, budget)
    level = next(c for c in env.verdicts[(0.9, KL)].criteria if c.name == "level_learning")
    assert level.values_p == (145, 145)  # updates at 1000, 2000, ..., 145,000
    grid, mean = seed_mean_curve([runs[RunKey(ENV, 1.0, s)].histories[EVAL_RETURN] for s in range(4)])
    assert grid[np.argmax(mean >= 90.0)] == 145_000.0


def test_a_solved_plateau_leaves_the_learning_window_to_judge() -> None:
    # CartPole-like: every p at the same final return; explained_variance is absent in the tail (degenerate
    # rollouts are left out of the rows), and p = 0.7 differs from p = 1 while learning.
    runs = synthetic_runs(1, ps=(1.0, 0.7), n_seeds=5)
    tail_start = 0.5 * T * STEP
    for key, run in list(runs.items()):
        h = run.histories[EXPLAINED_VARIANCE]
        values = h.values + (-0.5 if key.p == 0.7 else 0.0)
        keep = h.steps < tail_start
        replace(runs, key, EXPLAINED_VARIANCE, History(h.steps[keep], values[keep]))
    env = quiet(runs)
    by_name = {c.name: c for c in env.verdicts[(0.7, EXPLAINED_VARIANCE)].criteria}
    # No seed has a value in the tail: no number of seeds settles it, and it does not block the metric.
    assert by_name["level_tail"].verdict is Verdict.NOT_DECIDABLE
    assert "the tail window holds at most 0 values per seed" in by_name["level_tail"].note
    assert by_name["level_tail"].values_p == (0, 0)
    assert by_name["level_learning"].verdict is Verdict.DIFFERENT
    assert by_name["level_learning"].estimate == pytest.approx(-0.5, abs=0.02)
    assert env.verdicts[(0.7, EXPLAINED_VARIANCE)].verdict is Verdict.DIFFERENT
    assert env.verdicts[(0.7, EVAL_RETURN)].verdict is Verdict.EQUIVALENT


def test_a_window_with_too_few_values_leaves_that_seed_out() -> None:
    runs = synthetic_runs(2, ps=(1.0, 0.9), n_seeds=4)
    key = RunKey(ENV, 0.9, 3)
    h = runs[key].histories[KL_AFTER]
    keep = (h.steps < 0.5 * T * STEP) | (h.steps > (T - 3) * STEP)  # 3 values left in the tail
    replace(runs, key, KL_AFTER, History(h.steps[keep], h.values[keep]))
    with pytest.warns(ThresholdWarning, match=r"kl tail window: seeds without a value .*p=0\.9 seed=3: 3 \(too few\)"):
        env = analyse(runs, FACTS).envs[ENV]
    tail = next(c for c in env.verdicts[(0.9, KL)].criteria if c.name == "level_tail")
    assert (tail.n_p, tail.n_baseline) == (3, 4)
    # A minimum above what the window can hold (200 updates) is not decidable: more seeds cannot help.
    env = quiet(runs, windows=Windows(min_values=250))
    assert next(c for c in env.verdicts[(0.9, KL)].criteria if c.name == "level_tail").verdict \
        is Verdict.NOT_DECIDABLE


def test_value_bias_margin_is_scaled_by_the_baselines_return_mean() -> None:
    runs = synthetic_runs(3, ps=(1.0, 0.9), n_seeds=4)
    for key, run in list(runs.items()):  # return_mean -40 everywhere: the scale is its absolute value
        h = run.histories[RETURN_MEAN]
        replace(runs, key, RETURN_MEAN, History(h.steps, np.full(h.steps.size, -40.0)))
    env = quiet(runs)
    by_name = {c.name: c for c in env.verdicts[(0.9, VALUE_BIAS)].criteria}
    assert by_name["level_tail"].margin == pytest.approx(0.05 * 40.0)
    assert by_name["level_learning"].margin == pytest.approx(0.05 * 40.0)


def test_value_bias_without_return_mean_uses_the_declared_fallback_or_says_not_decidable() -> None:
    runs = synthetic_runs(3, ps=(1.0, 0.9), n_seeds=4)
    replace(runs, RunKey(ENV, 1.0, 0), RETURN_MEAN, None)
    with pytest.warns(ThresholdWarning, match=r"tail window: a baseline run lacks 'return_mean' there, so the "
                                              r"value_bias margin cannot be formed \(declare value_bias_fallback\)"):
        env = analyse(runs, FACTS).envs[ENV]
    assert env.verdicts[(0.9, VALUE_BIAS)].verdict is Verdict.NOT_DECIDABLE
    assert "no value_bias margin" in env.verdicts[(0.9, VALUE_BIAS)].deciding.note
    with pytest.warns(ThresholdWarning, match=r"is the declared value_bias_fallback 1\.5"):
        env = analyse(runs, FACTS, margins=Margins(value_bias_fallback=1.5)).envs[ENV]
    assert {c.margin for c in env.verdicts[(0.9, VALUE_BIAS)].criteria if c.name.startswith("level")} == {1.5}
    assert env.verdicts[(0.9, VALUE_BIAS)].verdict is Verdict.EQUIVALENT


def test_kl_levels_at_or_below_0_count_in_the_ratio_of_means() -> None:
    # 3 of 8 seeds at p average at or below 0 (a KL estimator can): the old log ratio dropped them and
    # called p equivalent although the arithmetic ratio of mean levels is about 0.6, beyond 1 / 1.5.
    runs = synthetic_runs(4, ps=(1.0, 0.9), n_seeds=8)
    tail = Span(0.5 * T * STEP, T * STEP)
    for seed in (0, 1, 2):
        key = RunKey(ENV, 0.9, seed)
        h = runs[key].histories[KL_AFTER]
        replace(runs, key, KL_AFTER, History(h.steps, h.values - 0.65))
    env = quiet(runs)
    by_name = {c.name: c for c in env.verdicts[(0.9, KL)].criteria}
    c = by_name["level_tail"]
    assert c.n_p == 8 and c.scale == "ratio of means"
    levels = {p: [float(np.mean(window_values(runs[RunKey(ENV, p, s)].histories[KL_AFTER], tail))) for s in range(8)]
              for p in (1.0, 0.9)}
    assert min(levels[0.9]) <= 0.0
    ratio = np.mean(levels[0.9]) / np.mean(levels[1.0])
    assert ratio < 1 / 1.5 and c.estimate == pytest.approx(math.log(ratio))
    assert c.verdict is not Verdict.EQUIVALENT
    assert by_name["variability_tail"].n_p == 8  # a shifted level leaves its noise alone
    # Seeds at exactly 0 on one side and a positive baseline: the interval still exists and is judged.
    for seed in range(8):
        key = RunKey(ENV, 0.9, seed)
        h = runs[key].histories[KL_AFTER]
        replace(runs, key, KL_AFTER, History(h.steps, np.zeros(h.steps.size)))
    c = next(c for c in quiet(runs).verdicts[(0.9, KL)].criteria if c.name == "level_tail")
    assert c.n_p == 8 and c.verdict is Verdict.DIFFERENT and c.ci_high < -math.log(1.5)


def test_a_baseline_that_never_learns_has_no_learning_window() -> None:
    runs = synthetic_runs(5, ps=(1.0, 0.9), n_seeds=4, return_drop=lambda p: 1.2)  # final return below 0
    with pytest.warns(ThresholdWarning, match=r"no learning window \(the baseline does not beat the random policy\)"):
        env = analyse(runs, FACTS).envs[ENV]
    assert env.windows["learning"] is None
    c = next(c for c in env.verdicts[(0.9, KL)].criteria if c.name == "level_learning")
    assert c.verdict is Verdict.NOT_DECIDABLE and "no learning window" in c.note
    assert env.verdicts[(0.9, EVAL_RETURN)].verdict is Verdict.NOT_DECIDABLE and open_p(env) == ()
