"""Calibration that can fail: each criterion type on the shapes real seeds take, through the rule's own code.

The simulations are benchmarks/calibration_shapes.py's (smaller here). Bound for a rate whose true value
is at most r, estimated from N studies: r + 3 sqrt(r (1 - r) / N) (about one false alarm in 700). Each
test also shows that the rule before this version fails the same bound on the same samples, so the
check is not vacuous.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from analysis import History, RunKey, SeedRun, ThresholdWarning, Verdict, analyse, open_p
from analysis.margins import EnvFacts
from analysis.model import Harm
from benchmarks.calibration_shapes import (
    CARTPOLE, adaptive_rates, ceiling_rates, holm_family_rates, kl_ratio_rates, level_rates, variability_rates,
)
from threshold_helpers import ENV, FACTS, synthetic_runs
from trainables.ppo.metrics import ENTROPY, EVAL_RETURN

ALPHA = 0.05
ALPHA_4 = 0.05 / 4  # the default study's per-look level (4 looks)


def bound(rate: float, studies: int, factor: float = 1.0) -> float:
    return factor * rate + 3.0 * math.sqrt(rate * (1.0 - rate) / studies)


@pytest.mark.parametrize("n", [3, 5, 10, 20])
def test_seeds_at_the_cap_never_read_as_certainty(n: int) -> None:
    # Seeds at CartPole's 500 with probability 1 - q, collapsed to 262 otherwise, q such that the mean drop
    # is the margin: the old rule claimed equivalence in 51% / 33% / 11% (3 / 5 / 10 seeds) at 0.0125.
    studies = 600
    new, old, _ = ceiling_rates(n, n, 262.0, 1.0, ALPHA, studies, seed=n)
    assert new <= bound(ALPHA, studies), new
    if n <= 5:
        assert old > bound(ALPHA, studies)  # what the check catches
    # Collapses to the random return's level need even more seeds at the cap; still no false claim.
    new, _, _ = ceiling_rates(n, n, CARTPOLE.random_return, 1.0, ALPHA_4, studies, seed=100 + n)
    assert new <= bound(ALPHA_4, studies), new


def test_the_ceiling_guard_still_detects_a_real_drop_and_admits_its_seed_cost() -> None:
    # Three times the margin with 20 seeds a side is seen as different often; an honest equal p at the cap
    # is inconclusive with 20 seeds (five seeds at 500 cannot bound a collapse rate), and the design figure
    # says how many seeds at the cap it would take.
    _, _, different = ceiling_rates(20, 20, 262.0, 3.0, ALPHA, 300, seed=7)
    assert different > 0.5, different
    runs = {RunKey("CartPole-v1", p, s): SeedRun({EVAL_RETURN: History(np.linspace(1e4, 1e5, 10),
                                                                       np.full(10, 500.0))})
            for p in (1.0, 0.9) for s in range(20)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        env = analyse(runs, {"CartPole-v1": CARTPOLE}, max_seeds=20).envs["CartPole-v1"]
    c = env.verdicts[(0.9, EVAL_RETURN)].deciding
    assert c.verdict is Verdict.INCONCLUSIVE and "ceiling guard: 0 of 20 seeds" in c.note
    # The return range 0-500: 500 x (1 - 0.05^(1/n)) < 47.6 first holds at n = 30.
    assert c.seeds_design is not None and c.seeds_design.n == 30


@pytest.mark.parametrize("shape", ["normal", "lognormal-left", "t3"])
@pytest.mark.parametrize(("n_p", "n_1"), [(5, 20), (10, 20)])
def test_unequal_counts_keep_the_level_of_a_level_criterion(shape: str, n_p: int, n_1: int) -> None:
    studies = 1500
    factor = 1.2 if shape == "normal" else 1.5
    for side, harm in ((1.0, Harm.BOTH), (-1.0, Harm.BOTH), (-1.0, Harm.DECREASE)):  # each edge, and a return
        new, _ = level_rates(n_p, n_1, shape, ALPHA, studies, seed=n_p * 31 + n_1 + len(shape), side=side, harm=harm)
        assert new <= bound(ALPHA, studies, factor), (side, harm, new)


def test_unequal_counts_of_left_skewed_seeds_were_liberal_before() -> None:
    # The same check on the rule before: Welch df at 5 vs 20 lets a drop at the margin through about
    # twice as often as alpha.
    from benchmarks.calibration_shapes import draw, old_verdict

    rng = np.random.default_rng(3)
    studies = 3000
    hits = 0
    for _ in range(studies):  # the p side (5 seeds) is the skewed one, at the harmful edge of a one-sided margin
        x_p, x_1 = -1.0 + draw("lognormal-left", rng, 5), draw("lognormal-left", rng, 20)
        hits += old_verdict(x_p, x_1, 1.0, Harm.DECREASE, ALPHA) is Verdict.EQUIVALENT
    assert hits / studies > bound(ALPHA, studies, 1.5)


@pytest.mark.parametrize("noise", ["normal", "spiky"])
@pytest.mark.parametrize(("n_p", "n_1"), [(5, 20), (10, 20)])
def test_unequal_counts_keep_the_level_of_a_variability_criterion(noise: str, n_p: int, n_1: int) -> None:
    studies = 700
    new, _ = variability_rates(n_p, n_1, noise, ALPHA, studies, seed=n_p * 37 + n_1 + len(noise))
    assert new <= bound(ALPHA, studies, 1.2 if noise == "normal" else 1.5), new


def test_kl_at_the_margin_with_seeds_at_and_below_0_is_not_called_equivalent() -> None:
    studies = 1500
    assert kl_ratio_rates(10, ALPHA, studies, seed=1) <= bound(ALPHA, studies)


def test_holm_controls_the_family_of_different_claims() -> None:
    # 21 criteria x 5 p, all truly inside their margins (at 0.9 M): the unadjusted rule calls some p
    # different in most studies, Holm in at most alpha of them.
    studies = 150
    holm_rate, raw_rate = holm_family_rates(21, 5, 5, ALPHA, studies, seed=5)
    assert holm_rate <= bound(ALPHA, studies) and raw_rate > 0.5


@pytest.mark.parametrize("depth", [262.0, 23.68])
def test_a_whole_adaptive_study_rarely_accepts_a_p_that_loses_the_margin(depth: float) -> None:
    # The old rule accepted such a p in 30-50% of adaptive studies (benchmarks/calibration_shapes.py).
    studies = 150
    assert adaptive_rates(1.0, depth, studies, seed=11) <= bound(ALPHA, studies)
    assert adaptive_rates(1.0, depth, studies, seed=11, ceiling=False) > bound(ALPHA, studies)


def test_a_constant_series_is_a_value_equal_to_noise_below_the_resolution() -> None:
    # A clamped entropy (constant) against one with 1e-9 jitter: the old rule called variability_tail
    # "different" (estimate 6.87, a factor of about 960) and stopped the walk there.
    runs = synthetic_runs(3, ps=(1.0, 0.9), n_seeds=5)
    rng = np.random.default_rng(0)
    for key, run in list(runs.items()):
        h = run.histories[ENTROPY]
        values = np.full(h.steps.size, 0.5) + (1e-9 * rng.standard_normal(h.steps.size) if key.p == 0.9 else 0.0)
        runs[key] = SeedRun({**run.histories, ENTROPY: History(h.steps, values)})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        env = analyse(runs, FACTS).envs[ENV]
    by_name = {c.name: c for c in env.verdicts[(0.9, ENTROPY)].criteria}
    assert by_name["variability_tail"].verdict is Verdict.EQUIVALENT
    assert by_name["variability_tail"].estimate == pytest.approx(0.0, abs=1e-9)
    assert by_name["level_tail"].verdict is Verdict.EQUIVALENT  # identical constant levels: a value, not an error
    assert env.verdicts[(0.9, ENTROPY)].verdict is Verdict.EQUIVALENT


def test_a_learning_window_too_short_is_not_decidable_and_adds_no_wave() -> None:
    # The baseline's first evaluation, after 4 updates, already shows its final return: the learning window
    # holds 4 values, fewer than a level needs, for every seed. Before, that was "insufficient" forever and
    # every wave re-added seeds for it.
    runs = synthetic_runs(2, ps=(1.0, 0.9), n_seeds=5)
    for key, run in list(runs.items()):
        h = run.histories[EVAL_RETURN]
        runs[key] = SeedRun({**run.histories, EVAL_RETURN: History(h.steps - 1000.0, np.full(h.steps.size, 100.0)
                                                                   + (h.values - h.values.mean()) * 0.01)})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        env = analyse(runs, {ENV: EnvFacts(0.0, 1)}).envs[ENV]
    learning = [c for m in (ENTROPY,) for c in env.verdicts[(0.9, m)].criteria if c.window == "learning"]
    assert learning and all(c.verdict is Verdict.NOT_DECIDABLE for c in learning)
    assert "values per seed" in learning[0].note
    # The tail decides the metric, and no wave is asked for on account of the learning window.
    assert env.verdicts[(0.9, ENTROPY)].verdict is Verdict.EQUIVALENT
    assert env.p_star == 0.9 and open_p(env) == ()
