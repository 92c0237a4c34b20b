"""False "equivalent" at the margin's edge when seeds pile up at a floor (docs/analysis.md, "Real seeds at
the margin's edge"; benchmarks/floor_calibration.py has the full table).

The world: CartPole-v1's 20 committed p = 1 seeds of value_bias variability_tail (the log of each seed's
update-to-update noise, 9 of them at the noise floor 0.498), resampled as whole seeds into a 5-seed p and
a 20-seed baseline; the p arm moved up by exactly the margin. The rule it replaces floored a side's SD at
resolution x M only, so a p arm that landed all on the floor (2% of studies) had an SD of 0.1 M and a mean
below the baseline's: 1.9 x alpha' of false "equivalent". The smaller side's seeds all tied now take the
other side's SD (analysis.statistics.side_sds).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis import statistics
from analysis.criteria import SCALE_LOG_RATIO, CriterionSpec, judge
from analysis.model import Harm, Verdict
from analysis.statistics import floored_sd, side_sds

ALPHA = 0.0125  # one-sided alpha' at one of four looks
FLOOR = math.log(0.4981396423456372)  # log of the noise floor: resolution x the value_bias level margin
BASE = np.array([FLOOR if v is None else v for v in (
    None, None, None, None, -0.186444, -0.270323, -0.293135, None, -0.602038, -0.558132,
    -0.34463, None, -0.391546, -0.4925, None, None, -0.48134, None, -0.595868, -0.297932)])
SPEC = CriterionSpec("value_bias", "variability_tail", "tail", SCALE_LOG_RATIO, Harm.INCREASE,
                     math.log(1.25), 0.1 * math.log(1.25))
STUDIES = 2500
BOUND = 1.33 * ALPHA  # the worst synthetic cell of docs/analysis.md's table


def old_side_sds(x_p: np.ndarray, x_1: np.ndarray, floor: float) -> tuple[float, float]:
    return floored_sd(x_p, floor), floored_sd(x_1, floor)


def draws(n_p: int, n_1: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.integers(0, BASE.size, (STUDIES, n_p)), rng.integers(0, BASE.size, (STUDIES, n_1))


def equivalent_rate(i_p: np.ndarray, i_1: np.ndarray, shift: float) -> float:
    return float(np.mean([judge(SPEC, BASE[a] + shift, BASE[b], ALPHA, plan=False).verdict is Verdict.EQUIVALENT
                          for a, b in zip(i_p, i_1)]))


def test_the_world_is_the_committed_one() -> None:
    assert int(np.sum(BASE == FLOOR)) == 9 and BASE.min() == FLOOR
    assert SPEC.margin == pytest.approx(0.2231436) and SPEC.sd_floor == pytest.approx(0.02231436)


def test_tied_side_takes_the_other_sides_sd() -> None:
    spread = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    sd = float(np.std(spread, ddof=1))
    tied = np.full(4, 7.0)
    assert side_sds(tied, spread, 0.1) == pytest.approx((sd, sd))
    assert side_sds(spread, tied, 0.1) == pytest.approx((sd, sd))
    assert side_sds(np.full(6, 7.0), spread, 0.1) == pytest.approx((0.1, sd))  # equal counts: Welch's own
    assert side_sds(np.full(8, 7.0), spread, 0.1) == pytest.approx((0.1, sd))  # the larger side: a point mass
    assert side_sds(tied, tied[:2] + 1.0, 0.1) == (0.1, 0.1)  # both tied: nothing to borrow, the floor stays
    x = np.array([1.0, 1.0, 1.5])  # not all tied: its own SD
    assert side_sds(x, spread, 0.1) == pytest.approx((np.std(x, ddof=1), sd))
    assert side_sds(np.array([4.0]), spread, 0.1) == pytest.approx((0.1, sd))


def test_margin_edge_false_equivalent_5_vs_20(monkeypatch: pytest.MonkeyPatch) -> None:
    i_p, i_1 = draws(5, 20, seed=2030)
    new = equivalent_rate(i_p, i_1, SPEC.margin)
    monkeypatch.setattr(statistics, "side_sds", old_side_sds)
    old = equivalent_rate(i_p, i_1, SPEC.margin)
    assert new <= BOUND < old, (new, old)
    # The cause: the studies whose p arm landed all on the floor (40 of 2500 here).
    tied = np.all(BASE[i_p] == FLOOR, axis=1)
    assert tied.sum() >= 20
    monkeypatch.undo()
    new_tied = equivalent_rate(i_p[tied], i_1[tied], SPEC.margin)
    monkeypatch.setattr(statistics, "side_sds", old_side_sds)
    old_tied = equivalent_rate(i_p[tied], i_1[tied], SPEC.margin)
    assert new_tied <= 0.1 and old_tied >= 0.5, (new_tied, old_tied)


def test_no_loss_still_accepted_20_vs_20(monkeypatch: pytest.MonkeyPatch) -> None:
    # Positive control: a p that loses nothing (same seeds, no shift), 20 seeds per side.
    i_p, i_1 = draws(20, 20, seed=2031)
    new = equivalent_rate(i_p[:500], i_1[:500], 0.0)
    monkeypatch.setattr(statistics, "side_sds", old_side_sds)
    old = equivalent_rate(i_p[:500], i_1[:500], 0.0)
    assert new >= 0.9 and abs(new - old) <= 0.01, (new, old)
