"""Lan-DeMets O'Brien-Fleming spending over looks (analysis/spending.py): the boundaries against a
simulated group-sequential test, a whole seed-wave study of one criterion at its margin's edge, the
positive control (more power at the last look than the even split), and the wiring into analyse()."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy import stats

from analysis import ThresholdWarning, analyse
from analysis.model import ThresholdError
from analysis.spending import SpendingError, look_fractions, nominal_levels, obf_boundaries, obf_spent, pocock_spent
from threshold_helpers import ENV, FACTS, synthetic_runs

ALPHA = 0.05
WAVES = (5, 10, 15, 20)  # the default plan's seeds per p at each look


def bound(rate: float, studies: int) -> float:
    return rate + 3.0 * math.sqrt(rate * (1.0 - rate) / studies)


def test_the_spending_function_and_the_four_look_boundaries() -> None:
    assert obf_spent(0.0, ALPHA) == 0.0 and obf_spent(1.0, ALPHA) == pytest.approx(ALPHA)
    levels = nominal_levels(look_fractions(WAVES, 20), ALPHA)
    # Tiny early, most of alpha at the last look (the even split: 0.0125 at each).
    assert levels[0] < 1e-3 and levels[-1] == pytest.approx(0.0427, abs=5e-4)
    assert nominal_levels(look_fractions(WAVES, 20), ALPHA, "even") == (0.0125,) * 4
    assert nominal_levels([1.0], ALPHA)[0] == pytest.approx(ALPHA)
    # A skipped wave (looks at 5 and 20 seeds only) changes the last level.
    assert nominal_levels(look_fractions((5, 20), 20), ALPHA)[-1] != pytest.approx(levels[-1], abs=1e-4)


def test_the_boundaries_keep_the_family_error_of_a_group_sequential_test() -> None:
    # Brownian motion observed at the fractions: crossing any boundary is a false claim under the null.
    rng = np.random.default_rng(1)
    studies = 200_000
    for t in ((0.25, 0.5, 0.75, 1.0), (0.25, 1.0), (0.3, 0.45, 0.9)):
        z = np.cumsum(rng.standard_normal((studies, len(t))) * np.sqrt(np.diff(np.r_[0.0, t])), axis=1) / np.sqrt(t)
        for spending, spent in (("obf", obf_spent), ("pocock", pocock_spent)):
            c = np.array(obf_boundaries(t, ALPHA, spending))
            rate = float(np.mean((z >= c).any(axis=1)))
            assert rate <= bound(spent(t[-1], ALPHA), studies), (spending, t, rate)
            assert rate >= spent(t[-1], ALPHA) - 3.0 * math.sqrt(ALPHA / studies), (spending, t, rate)


def _wave_study(level_of_look, studies: int, delta: float, seed: int) -> float:
    """P(a one-sided equivalence claim at some look) of a study adding 5 seeds per side per wave, the
    true difference ``delta`` margins below the edge (0: at the edge), Welch t at each look's level."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((studies, 20)) + (-1.0 + delta)  # p minus baseline, margin 1, harm decrease
    y = rng.standard_normal((studies, 20))
    claimed = np.zeros(studies, dtype=bool)
    for k, n in enumerate(WAVES):
        a, b = x[:, :n], y[:, :n]
        se = np.sqrt(a.var(axis=1, ddof=1) / n + b.var(axis=1, ddof=1) / n)
        df = se ** 4 / ((a.var(axis=1, ddof=1) / n) ** 2 / (n - 1) + (b.var(axis=1, ddof=1) / n) ** 2 / (n - 1))
        low = a.mean(axis=1) - b.mean(axis=1) - stats.t.ppf(1.0 - level_of_look[k], df) * se
        claimed |= low > -1.0
    return float(np.mean(claimed))


def test_a_seed_wave_study_keeps_alpha_and_gains_power_at_the_last_look() -> None:
    studies = 20_000
    obf = nominal_levels(look_fractions(WAVES, 20), ALPHA)
    even = nominal_levels(look_fractions(WAVES, 20), ALPHA, "even")
    assert _wave_study(obf, studies, 0.0, seed=2) <= bound(ALPHA, studies)
    # Positive control: a p truly 1 margin inside (delta = 1) is claimed more often than under the even split.
    assert _wave_study(obf, studies, 1.0, seed=3) > _wave_study(even, studies, 1.0, seed=3) + 0.05


def test_analyse_takes_the_spending_and_rejects_bad_fractions() -> None:
    runs = synthetic_runs(7, n_seeds=10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        even = analyse(runs, FACTS, looks=4)
        obf = analyse(runs, FACTS, looks=4, spending="obf")
        assert even.alpha_per_look == 0.0125 and obf.alpha_per_look == pytest.approx(0.0427, abs=5e-4)
        assert obf.envs[ENV].alpha_per_look == obf.alpha_per_look and obf.look_fractions == (0.25, 0.5, 0.75, 1.0)
        with pytest.raises(ThresholdError, match="increase"):
            analyse(runs, FACTS, spending="obf", look_fractions=(0.5, 0.5))
        pocock = analyse(runs, FACTS, looks=4, spending="pocock")
        assert pocock.alpha_per_look == pytest.approx(0.0209, abs=5e-4)  # Pocock-like: less at the last look
        with pytest.raises(ThresholdError, match="spending must be"):
            analyse(runs, FACTS, spending="haybittle")
    with pytest.raises(SpendingError, match="seeds"):
        look_fractions((0, 5), 20)
