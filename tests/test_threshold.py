"""study.threshold on synthetic studies whose answer is known by construction: verdicts, the walk, errors."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy import stats

from analysis.summary import analysis_summary
from analysis.margins import EnvFacts, Margins
from analysis import (
    Harm, History, RunKey, SeedRun, ThresholdError, ThresholdWarning, Verdict, Windows, analyse, combine,
    decide, open_p, variability, difference_interval,
)
from threshold_helpers import ENTROPY, ENV, EVAL_RETURN, FACTS, KL, PS, synthetic_runs
from trainables.ppo.metrics import KL_AFTER, STABILITY_METRICS


def quiet_analyse(runs: dict[RunKey, SeedRun], **kwargs: object):  # type: ignore[no-untyped-def]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        return analyse(runs, FACTS, **kwargs)  # type: ignore[arg-type]


def drift_below_07(p: float) -> float:
    return 0.5 if p < 0.7 else 0.0


def test_same_distribution_with_small_noise_is_equivalent_everywhere() -> None:
    for seed in range(30, 34):
        env = quiet_analyse(synthetic_runs(seed, n_seeds=10)).envs[ENV]
        assert env.p_star == 0.5, (seed, env.stop_reason)
        assert env.stop_p is None and env.p_different is None and env.non_monotone == ()
        assert {v.verdict for v in env.verdicts.values()} == {Verdict.EQUIVALENT}
        assert open_p(env) == ()
        assert env.stop_reason.startswith("every tested p is equivalent")


def test_entropy_drift_below_07_stops_the_walk_there() -> None:
    for seed in range(20, 24):
        env = quiet_analyse(synthetic_runs(seed, n_seeds=10, entropy_drift=drift_below_07)).envs[ENV]
        assert (env.p_star, env.stop_p, env.stop_metric) == (0.7, 0.65, ENTROPY), (seed, env.stop_reason)
        assert env.stop_verdict is Verdict.DIFFERENT and env.p_different == 0.65
        # The drift ramps up over training, so the tail level (mean +0.375) is far past the margin 0.05.
        assert env.stop_criterion == "level_tail"
        assert env.stop_reason.startswith("p = 0.65: entropy level_tail different")
        assert open_p(env) == ()  # a different stop is settled


def test_kl_noisier_below_08_is_caught_by_variability() -> None:
    # Noise 0.1 per update: above the resolution floor (0.1 x the kl level margin, about 0.03 here).
    env = quiet_analyse(synthetic_runs(5, n_seeds=10, noise_sd=0.1,
                                       noise_factor=lambda p: 2.0 if p < 0.8 else 1.0)).envs[ENV]
    assert (env.p_star, env.stop_p, env.stop_metric) == (0.8, 0.75, KL), env.stop_reason
    tail = next(c for c in env.verdicts[(0.75, KL)].criteria if c.name == "variability_tail")
    assert tail.verdict is Verdict.DIFFERENT and tail.scale == "log ratio"
    assert tail.estimate == pytest.approx(math.log(2.0), abs=0.08)
    # A steadier kl (half the noise) is never held against p.
    env = quiet_analyse(synthetic_runs(6, n_seeds=10, noise_sd=0.1,
                                       noise_factor=lambda p: 0.5 if p < 1 else 1.0)).envs[ENV]
    assert all(env.verdicts[(p, KL)].verdict is Verdict.EQUIVALENT for p in env.p_values)


def test_return_is_one_sided_higher_is_equivalent_lower_is_different() -> None:
    runs = synthetic_runs(6, n_seeds=10, return_drop=lambda p: {0.9: -0.3, 0.8: 0.3}.get(p, 0.0))
    env = quiet_analyse(runs).envs[ENV]
    assert env.verdicts[(0.9, EVAL_RETURN)].verdict is Verdict.EQUIVALENT  # 30% better
    worse = env.verdicts[(0.8, EVAL_RETURN)]
    assert worse.verdict is Verdict.DIFFERENT and worse.deciding.harm is Harm.DECREASE
    assert worse.estimate == pytest.approx(-30.0, abs=2.0)
    assert worse.margin == pytest.approx(10.0, rel=0.02)  # 10% of the baseline's gap over random (0)
    assert (env.p_star, env.stop_p, env.stop_metric) == (0.9, 0.8, EVAL_RETURN)


def test_p_different_and_non_monotone_flags() -> None:
    # p = 0.8 clearly worse, p = 0.75 and below fine again: p* = 0.9, the rest flagged. "Different" is a
    # fixed sequence from the lowest p upward, so a difference at 0.8 alone, above p's that are not shown
    # different, is not claimed (Holm over every test of every p claimed it); the unadjusted figure keeps it.
    runs = synthetic_runs(7, n_seeds=10, return_drop=lambda p: 0.4 if p == 0.8 else 0.0)
    env = quiet_analyse(runs).envs[ENV]
    assert (env.p_star, env.p_different, env.p_different_unadjusted, env.stop_p) == (0.9, None, 0.8, 0.8)
    assert env.non_monotone == (0.75, 0.7, 0.65, 0.5)
    # The same drop from 0.8 down to the lowest p: shown different all the way up to 0.8.
    runs = synthetic_runs(7, n_seeds=10, return_drop=lambda p: 0.4 if p <= 0.8 else 0.0)
    assert quiet_analyse(runs).envs[ENV].p_different == 0.8
    # The largest p shown different is reported even when the walk stopped above it for lack of data.
    runs = synthetic_runs(8, n_seeds=10, return_drop=lambda p: 0.4 if p <= 0.7 else 0.0)
    runs = {k: v for k, v in runs.items() if not (k.p == 0.8 and k.seed >= 2)}
    env = quiet_analyse(runs).envs[ENV]
    assert (env.p_star, env.stop_p, env.stop_verdict, env.p_different) == (0.9, 0.8, Verdict.INSUFFICIENT, 0.7)


def test_two_seeds_are_insufficient_and_open() -> None:
    with pytest.warns(ThresholdWarning):
        result = analyse(synthetic_runs(0, n_seeds=2, ps=(1.0, 0.9, 0.75)), FACTS)
    env = result.envs[ENV]
    assert {v.verdict for v in env.verdicts.values()} == {Verdict.INSUFFICIENT}
    assert env.p_star == 1.0 and env.stop_p == 0.9 and env.stop_verdict is Verdict.INSUFFICIENT
    assert "insufficient" in env.stop_reason
    note = env.verdicts[(0.9, KL)].deciding.note
    assert "2 seed(s) at p and 2 at the baseline" in note and ">= 3" in note
    assert open_p(env) == (1.0, 0.9)


def test_one_p_with_too_few_seeds_stops_the_walk_there() -> None:
    runs = {k: v for k, v in synthetic_runs(7, n_seeds=10).items() if not (k.p == 0.75 and k.seed > 1)}
    env = quiet_analyse(runs).envs[ENV]
    assert env.verdicts[(0.75, KL)].verdict is Verdict.INSUFFICIENT
    assert (env.p_star, env.stop_p, env.stop_verdict) == (0.8, 0.75, Verdict.INSUFFICIENT)
    assert open_p(env) == (1.0, 0.75)
    assert env.non_monotone == (0.7, 0.65, 0.5)


def test_inconclusive_stop_is_open_and_says_how_many_seeds() -> None:
    # A 5% drop with 20% seed noise and 5 seeds: neither inside nor beyond the 10% margin.
    runs = synthetic_runs(3, n_seeds=5, ps=(1.0, 0.9), return_sd=0.2, return_drop=lambda p: 0.05 * (p < 1))
    env = quiet_analyse(runs).envs[ENV]
    v = env.verdicts[(0.9, EVAL_RETURN)]
    assert v.verdict is Verdict.INCONCLUSIVE and env.stop_verdict is Verdict.INCONCLUSIVE
    assert open_p(env) == (1.0, 0.9)
    needed = v.deciding.seeds_needed
    assert needed is not None and (needed.n is None or needed.n > 5), needed


def test_looks_split_alpha_and_widen_every_interval() -> None:
    runs = synthetic_runs(9, n_seeds=5, ps=(1.0, 0.9))
    one, four = quiet_analyse(runs), quiet_analyse(runs, looks=4)
    assert (one.ci_level, four.ci_level) == (pytest.approx(0.9), pytest.approx(0.975))
    assert four.alpha_per_look == pytest.approx(0.0125)
    a = one.envs[ENV].verdicts[(0.9, EVAL_RETURN)].deciding
    b = four.envs[ENV].verdicts[(0.9, EVAL_RETURN)].deciding
    ratio = stats.t.ppf(1 - 0.0125, a.df) / stats.t.ppf(0.95, a.df)
    assert (b.ci_high - b.ci_low) == pytest.approx((a.ci_high - a.ci_low) * ratio, rel=1e-9)


def test_difference_interval_and_decide_by_hand() -> None:
    x, y = np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0, 6.0])
    ci = difference_interval(x, y, 0.9)
    a, b = 1.0 / 3, 4.0 / 3  # var/n per side
    df = (a + b) ** 2 / (a * a / 2 + b * b / 2)
    half = stats.t.ppf(0.95, df) * math.sqrt(a + b)
    assert (ci.estimate, ci.df) == (pytest.approx(-2.0), pytest.approx(df))
    assert (ci.low, ci.high) == (pytest.approx(-2.0 - half), pytest.approx(-2.0 + half))
    # scipy's Welch test agrees on the degrees of freedom and the standard error (equal counts).
    res = stats.ttest_ind(x, y, equal_var=False)
    assert res.df == pytest.approx(df) and res.statistic == pytest.approx(-2.0 / math.sqrt(a + b))
    # Unequal counts: Hsu's df, min(n) - 1, with the same standard error.
    y4 = np.array([2.0, 4.0, 6.0, 8.0])
    ci4 = difference_interval(x, y4, 0.9)
    se4 = math.sqrt(1.0 / 3 + (20.0 / 3) / 4)
    assert ci4.df == 2.0 and ci4.high - ci4.estimate == pytest.approx(stats.t.ppf(0.95, 2) * se4)
    # Zero noise without a floor: the interval is the point; with a floor it is not.
    assert difference_interval(np.full(3, 5.0), np.full(3, 5.0), 0.9)[:3] == (0.0, 0.0, 0.0)
    floored = difference_interval(np.full(3, 5.0), np.full(3, 5.0), 0.9, sd_floor=0.1)
    assert floored.low == pytest.approx(-stats.t.ppf(0.95, 4) * 0.1 * math.sqrt(2 / 3))
    m = 1.0
    assert decide(-0.5, 0.5, m, Harm.BOTH) is Verdict.EQUIVALENT
    assert decide(-1.5, 0.5, m, Harm.BOTH) is Verdict.INCONCLUSIVE
    assert decide(1.1, 2.0, m, Harm.BOTH) is Verdict.DIFFERENT
    assert decide(-3.0, -1.2, m, Harm.BOTH) is Verdict.DIFFERENT
    assert decide(-0.9, 5.0, m, Harm.DECREASE) is Verdict.EQUIVALENT  # a rise never hurts
    assert decide(-3.0, -1.1, m, Harm.DECREASE) is Verdict.DIFFERENT
    assert decide(-3.0, 0.9, m, Harm.INCREASE) is Verdict.EQUIVALENT  # a fall never hurts
    assert decide(1.1, 3.0, m, Harm.INCREASE) is Verdict.DIFFERENT
    assert decide(0.5, 1.5, m, Harm.INCREASE) is Verdict.INCONCLUSIVE


def test_combine_order() -> None:
    v = Verdict
    assert combine([v.EQUIVALENT, v.INCONCLUSIVE, v.INSUFFICIENT, v.DIFFERENT]) is v.DIFFERENT
    assert combine([v.EQUIVALENT, v.INCONCLUSIVE, v.INSUFFICIENT]) is v.INSUFFICIENT
    assert combine([v.EQUIVALENT, v.INCONCLUSIVE]) is v.INCONCLUSIVE
    assert combine([v.EQUIVALENT, v.EQUIVALENT]) is v.EQUIVALENT


def test_variability_by_hand() -> None:
    # diff of [0, 1, 3, 6] = [1, 2, 3]: std (ddof=1) 1, divided by sqrt(2).
    assert variability(np.array([0.0, 1.0, 3.0, 6.0])) == pytest.approx(1 / np.sqrt(2))
    noise = np.random.default_rng(0).normal(0.0, 0.1, 2000)
    assert variability(np.linspace(0.0, 50.0, 2000) + noise) == pytest.approx(variability(noise), rel=0.01)
    assert math.isnan(variability(np.array([1.0, 2.0])))


def test_every_metric_gets_its_criteria() -> None:
    env = quiet_analyse(synthetic_runs(1, ps=(1.0, 0.9))).envs[ENV]
    assert {m for _, m in env.verdicts} == set(STABILITY_METRICS)
    assert [c.name for c in env.verdicts[(0.9, EVAL_RETURN)].criteria] == ["final_return"]
    assert [c.name for c in env.verdicts[(0.9, KL)].criteria] == [
        "level_tail", "level_learning", "variability_tail", "variability_learning"]


def test_analysis_is_reproducible() -> None:
    runs = synthetic_runs(10, entropy_drift=drift_below_07)
    assert analysis_summary(quiet_analyse(runs), "x") == analysis_summary(quiet_analyse(runs), "x")


def test_missing_baseline_is_a_clear_error() -> None:
    runs = synthetic_runs(0, ps=(0.9, 0.5), n_seeds=3)
    with pytest.raises(ThresholdError, match=r"env 'Synth-v0': no baseline runs with p = 1; "
                                             r"found p = 0\.9, 0\.5"):
        analyse(runs, FACTS)


def test_bad_arguments_are_clear_errors() -> None:
    runs = synthetic_runs(0, ps=(1.0, 0.9), n_seeds=3)
    with pytest.raises(ThresholdError, match=r"alpha must be in \(0, 0\.5\), got 0\.5"):
        analyse(runs, FACTS, alpha=0.5)
    with pytest.raises(ThresholdError, match=r"looks must be an integer >= 1 \(planned seed waves\), got 0"):
        analyse(runs, FACTS, looks=0)
    with pytest.raises(ThresholdError, match=r"no EnvFacts for env 'Synth-v0' \(facts given for: Other-v0\)"):
        analyse(runs, {"Other-v0": EnvFacts(0.0, 1)})
    with pytest.raises(ThresholdError, match=r"SeedRun.status must be one of completed, diverged, got 'stopped'"):
        SeedRun({}, "stopped")
    with pytest.raises(ThresholdError, match=r"Windows.tail_fraction must be in \(0, 1\], got 0"):
        Windows(tail_fraction=0)
    with pytest.raises(ThresholdError, match=r"expected a SeedRun, got dict"):
        analyse({RunKey(ENV, 1.0, 0): {KL: History(np.zeros(1), np.zeros(1))}}, FACTS)  # type: ignore[dict-item]


def test_metric_missing_everywhere_is_not_decidable_not_an_error() -> None:
    runs = {k: SeedRun({m: h for m, h in r.histories.items() if m not in (KL, KL_AFTER)}) for k, r in
            synthetic_runs(0, ps=(1.0, 0.9), n_seeds=4).items()}
    with pytest.warns(ThresholdWarning, match=r"metric 'kl_after' is missing from every run"):
        env = analyse(runs, FACTS).envs[ENV]
    assert env.verdicts[(0.9, KL)].verdict is Verdict.NOT_DECIDABLE
    assert open_p(env) == ()  # more seeds cannot bring a metric nobody logged
    assert env.stop_metric == KL and env.p_star == 1.0


def test_margins_are_used_as_declared() -> None:
    runs = synthetic_runs(2, n_seeds=10, ps=(1.0, 0.9), level_shift=lambda p: 0.08 * (p < 1))
    env = quiet_analyse(runs).envs[ENV]
    ent = env.verdicts[(0.9, ENTROPY)]
    assert ent.margin == pytest.approx(0.05) and ent.verdict is Verdict.DIFFERENT  # shift 0.08 > 0.05
    env = quiet_analyse(runs, margins=Margins(entropy=0.2, explained_variance=0.2, value_bias=0.1)).envs[ENV]
    ent = env.verdicts[(0.9, ENTROPY)]
    assert ent.margin == pytest.approx(0.2) and ent.verdict is Verdict.EQUIVALENT
    # Continuous control: the entropy margin is per action dimension.
    env = analyse(runs, {ENV: EnvFacts(0.0, 6)}, margins=Margins(entropy=0.05)).envs[ENV]
    assert env.verdicts[(0.9, ENTROPY)].margin == pytest.approx(0.3)
    assert PS[0] == 1.0
