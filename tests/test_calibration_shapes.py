"""Calibration that can fail: each criterion type on the shapes real seeds take, through the rule's own code.

The simulations are benchmarks/calibration_shapes.py's (smaller here); every verdict is
``analysis.criteria.judge`` with the spec the analysis builds (SD floor and ceiling guard included,
checked against ``analyse`` below). Bound for a rate whose true value is at most r, estimated from N
studies: r + 3 sqrt(r (1 - r) / N) (about one false alarm in 700).

Each test carries three rules over the same samples (benchmarks.calibration_shapes.RULES):

- "new": the analysis's rule. It must meet every bound and every positive control.
- "never": a rule that never settles anything. It meets every "at most alpha" bound, so each test also
  has a positive control (an acceptance or detection rate at a stated effect and seed count) that
  "never" fails.
- "old": the rule before this version (Welch df at any counts, no SD floor, no ceiling guard, kl as a
  log ratio without the seeds at or below 0). A **contrast** cell asserts that the old rule's rate lies
  at least 3 of its Monte-Carlo SEs beyond the bound on those same samples; a cell where it does not is
  labelled a **level check** (it shows the new rule's level, not that the change was needed).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from analysis import History, RunKey, SeedRun, ThresholdWarning, Verdict, analyse, open_p
from analysis.criteria import judge
from analysis.margins import EnvFacts, Margins
from analysis.model import Harm
from analysis.statistics import ceiling_seeds
from benchmarks.calibration_shapes import (
    CAP, CARTPOLE, RETURN_MARGIN, Rates, adaptive_rates, below_cap_rates, ceiling_rates, holm_family_rates,
    kl_collapse_rates, kl_ratio_rates, kl_spec, level_rates, never_decide, new_rule, return_spec, variability_rates,
)
from threshold_helpers import ENV, FACTS, synthetic_runs
from trainables.ppo.metrics import ENTROPY, EVAL_RETURN, KL

ALPHA = 0.05
ALPHA_4 = 0.05 / 4  # the default study's per-look level (4 looks)
NEW_AND_NEVER = {"new": new_rule, "never": never_decide}


def bound(rate: float, studies: int, factor: float = 1.0) -> float:
    return factor * rate + 3.0 * math.sqrt(factor * rate * (1.0 - factor * rate) / studies)


def assert_contrast(r: Rates, limit: float, what: str = "equivalent") -> None:
    """The new rule within ``limit``, the old one at least 3 Monte-Carlo SEs beyond it, on the same samples."""
    verdict = Verdict.EQUIVALENT if what == "equivalent" else Verdict.DIFFERENT
    new, old, se = r.rate("new", verdict), r.rate("old", verdict), r.se("old", verdict)
    assert new <= limit, (new, limit)
    assert old - 3.0 * se > limit, f"old rule {old:.4f} (SE {se:.4f}) not 3 SE beyond {limit:.4f}: no contrast"


def assert_control(r: Rates, at_least: float, what: str = "equivalent") -> None:
    """The positive control: the new rule settles at least this often, a rule that never decides does not."""
    verdict = Verdict.EQUIVALENT if what == "equivalent" else Verdict.DIFFERENT
    assert r.rate("new", verdict) >= at_least, (r.rate("new", verdict), at_least)
    assert r.rate("never", verdict) < at_least


def test_the_simulated_specs_are_the_ones_analyse_builds() -> None:
    # The return spec of a CartPole study (margin, SD floor, ceiling guard) and the kl level spec (Fieller,
    # SD floor from the baseline's level): judge with the simulation's spec gives analyse's result.
    rng = np.random.default_rng(0)
    steps = np.linspace(1e4, 1e5, 10)
    finals = {1.0: np.minimum(rng.normal(480.0, 15.0, 5), CAP), 0.9: np.array([500.0, 500.0, 262.0, 500.0, 499.0])}
    runs = {RunKey("CartPole-v1", p, s): SeedRun({EVAL_RETURN: History(steps, np.full(10, v))})
            for p, values in finals.items() for s, v in enumerate(values)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        env = analyse(runs, {"CartPole-v1": CARTPOLE}, looks=1).envs["CartPole-v1"]
    got = env.verdicts[(0.9, EVAL_RETURN)].deciding
    margin = Margins().return_margin(float(np.mean(finals[1.0])), CARTPOLE.random_return)
    ours = judge(return_spec(margin), finals[0.9], finals[1.0], ALPHA, plan=False)
    assert (ours.verdict, ours.margin, ours.sd_floor) == (got.verdict, got.margin, got.sd_floor)
    assert ours.ci_low == pytest.approx(got.ci_low) and "ceiling guard" in got.note
    assert return_spec().margin == pytest.approx(RETURN_MARGIN)  # every baseline seed at the cap
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        env = analyse(synthetic_runs(1, ps=(1.0, 0.9), n_seeds=5), FACTS).envs[ENV]
    kl = next(c for c in env.verdicts[(0.9, KL)].criteria if c.name == "level_tail")
    spec = kl_spec(1.0 - 0.5 * 0.75)  # the synthetic kl's tail level (the ramp's mean over the last half)
    assert (kl.scale, kl.harm, kl.margin) == (spec.scale, spec.harm, spec.margin)
    assert kl.sd_floor == pytest.approx(spec.sd_floor, rel=0.02)


@pytest.mark.parametrize("n", [3, 5, 10, 20])
def test_seeds_at_the_cap_never_read_as_certainty(n: int) -> None:
    # Seeds at CartPole's 500 with probability 1 - q, collapsed otherwise, q such that the mean drop is the
    # margin: "equivalent" is a false claim.
    studies = 500
    # Collapses to 262 at alpha 0.05: contrast for n <= 10 (old 0.50 / 0.33 / 0.13 against the bound 0.079),
    # a level check at 20 seeds (old 0.076).
    r = ceiling_rates(n, n, 262.0, 1.0, ALPHA, studies, seed=n)
    if n <= 10:
        assert_contrast(r, bound(ALPHA, studies))
    else:
        assert r.eq("new") <= bound(ALPHA, studies), r.eq("new")  # level check
    # Collapses to the random return at the default per-look level: a contrast at every n (old 0.69 at 3
    # seeds down to 0.11 at 20, against a bound of 0.027).
    assert_contrast(ceiling_rates(n, n, CARTPOLE.random_return, 1.0, ALPHA_4, studies, seed=100 + n),
                    bound(ALPHA_4, studies))
    # Positive control where the guard is idle: seeds well below the cap (mean 420, SD 20) and an equal p are
    # accepted (3 seeds: 0.62, 5: 0.91, 10 and 20: 1.00 in 200 studies).
    at_least = {3: 0.45, 5: 0.8, 10: 0.95, 20: 0.95}[n]
    assert_control(below_cap_rates(n, 420.0, 20.0, ALPHA, 200, seed=n, rules=NEW_AND_NEVER), at_least)
    # At the cap the plan cannot settle an equal p with n <= 20 seeds: five (twenty) seeds at 500 cannot
    # exclude that 45% (14%) of seeds collapse. Every seed at 500 is inconclusive at n, at both levels; what
    # can be shown is that it becomes equivalent at the seed count where the guard allows it (30 at alpha
    # 0.05, 44 at 0.0125: 500 x (1 - alpha^(1/n)) < 47.6), and not one seed earlier.
    for alpha in (ALPHA, ALPHA_4):
        assert ceiling_rates(n, n, 262.0, 0.0, alpha, 1, seed=0).eq("new") == 0.0
        first = ceiling_seeds(RETURN_MARGIN, CAP, alpha)
        assert first == {ALPHA: 30, ALPHA_4: 44}[alpha]
        assert_control(ceiling_rates(first, first, 262.0, 0.0, alpha, 1, seed=0, rules=NEW_AND_NEVER), 1.0)
        assert ceiling_rates(first - 1, first - 1, 262.0, 0.0, alpha, 1, seed=0).eq("new") == 0.0


def test_the_ceiling_guard_still_detects_a_real_drop_and_admits_its_seed_cost() -> None:
    # Three times the margin with 20 seeds a side is seen as different often (never deciding: never); an
    # honest equal p at the cap is inconclusive with 20 seeds (five seeds at 500 cannot bound a collapse
    # rate), and the design figure says how many seeds at the cap it would take.
    r = ceiling_rates(20, 20, 262.0, 3.0, ALPHA, 300, seed=7, rules=NEW_AND_NEVER)
    assert_control(r, 0.5, "different")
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
    # Level checks: at alpha 0.05 the old Welch rule is within these bounds at this size too (here at most
    # 0.076; its true worst rate, 1.96 x alpha for left-skewed seeds at 5 vs 20, against Hsu's 1.23 x, would
    # take about 6000 studies per cell to show). The contrast is at the default per-look level 0.0125, where
    # the two rules differ fivefold: the next test.
    studies = 800
    factor = 1.2 if shape == "normal" else 1.5
    for side, harm in ((1.0, Harm.BOTH), (-1.0, Harm.BOTH), (-1.0, Harm.DECREASE)):  # each edge, and a return
        r = level_rates(n_p, n_1, shape, ALPHA, studies, seed=n_p * 31 + n_1 + len(shape), side=side, harm=harm,
                        rules=NEW_AND_NEVER)
        assert r.eq("new") <= bound(ALPHA, studies, factor), (side, harm, r.eq("new"))
    # Positive control: an equal p, seed SD half the margin, is accepted (5 vs 20: 0.89-0.91, 10 vs 20:
    # 0.98-1.00 in 200 studies).
    power = level_rates(n_p, n_1, shape, ALPHA, 200, seed=1, side=0.0, sd=0.5, rules=NEW_AND_NEVER)
    assert_control(power, 0.75)


def test_unequal_counts_of_left_skewed_seeds_were_liberal_before() -> None:
    # Contrast: the final return without a bound, left-skewed seeds, 5 at p (at the margin's harmful edge) vs
    # 20 at the baseline, at the default per-look level 0.0125. Welch's df let 3.0 x alpha' through (0.038),
    # Hsu's 0.6 x (in 200,000 studies); here on the same 2500 samples, against the bound at alpha' itself.
    studies = 2500
    r = level_rates(5, 20, "lognormal-left", ALPHA_4, studies, seed=3, side=-1.0, harm=Harm.DECREASE)
    assert_contrast(r, bound(ALPHA_4, studies))
    # Positive control on the same criterion and counts: an equal p (seed SD half the margin) is accepted in
    # 0.74 of 300 studies.
    assert_control(level_rates(5, 20, "lognormal-left", ALPHA_4, 300, seed=4, side=0.0, sd=0.5,
                               harm=Harm.DECREASE, rules=NEW_AND_NEVER), 0.55)


@pytest.mark.parametrize("noise", ["normal", "spiky"])
@pytest.mark.parametrize(("n_p", "n_1"), [(5, 20), (10, 20)])
def test_unequal_counts_keep_the_level_of_a_variability_criterion(noise: str, n_p: int, n_1: int) -> None:
    # Level checks: the old Welch rule meets these bounds too (0.92-1.22 x alpha at 0.05, at most 1.57 x at
    # 0.0125 in 100,000 studies: no cell where it is several SE out at a test's size).
    studies = 500
    r = variability_rates(n_p, n_1, noise, ALPHA, studies, seed=n_p * 37 + n_1 + len(noise), rules=NEW_AND_NEVER)
    assert r.eq("new") <= bound(ALPHA, studies, 1.2 if noise == "normal" else 1.5), r.eq("new")
    # Positive control: the same noise at p as at the baseline is accepted (normal 0.43 / 0.70, spiky
    # 0.30 / 0.47 at 5 / 10 vs 20 in 20,000 studies; a 40-value window is a short one).
    power = variability_rates(n_p, n_1, noise, ALPHA, 150, seed=n_p + len(noise), factor=1.0, rules=NEW_AND_NEVER)
    assert_control(power, 0.15)


def test_kl_at_the_margin_with_seeds_at_and_below_0_is_not_called_equivalent() -> None:
    # Level check: a true ratio of means of 1.5 (the edge), seed SD as large as the mean (16% of seeds <= 0):
    # the old log ratio rejects that spread as well (old 0.007).
    studies = 1000
    r = kl_ratio_rates(10, ALPHA, studies, seed=1)
    assert r.eq("new") <= bound(ALPHA, studies), r.eq("new")
    # Contrast: 30% of the seeds at p barely move (a KL estimate just below 0), the rest at the baseline's
    # level, so the ratio of means sits on the edge 1 / 1.5. The old rule dropped those seeds and called it
    # equivalent in 0.87 of studies. Fieller, on a two-point mixture like this, is itself above alpha
    # (0.064 at 20 seeds in 2000 studies; 0.083 at 10, 0.13 at 5: a known limit, docs/analysis.md), so the
    # bound here is the 1.5 x alpha allowed for non-normal seeds, which it meets at 20 seeds only.
    assert_contrast(kl_collapse_rates(20, ALPHA, 300, seed=20), bound(ALPHA, 300, 1.5))
    # Positive control: an equal KL level (seed SD half the mean), 20 seeds, accepted in 0.59 of 200 studies.
    assert_control(kl_ratio_rates(20, ALPHA, 200, seed=21, ratio=1.0, cv=0.5, rules=NEW_AND_NEVER), 0.35)


def test_holm_controls_the_family_of_different_claims() -> None:
    # 21 criteria x 2 p, all truly inside their margins (at 0.9 M): the unadjusted rule calls some p
    # different in most studies (contrast), Holm in at most alpha of them.
    studies = 60
    null = holm_family_rates(21, 2, 5, ALPHA, studies, seed=5)
    assert null["holm"] <= bound(ALPHA, studies) and null["raw"] - 3 * math.sqrt(0.25 / studies) > bound(ALPHA, studies)
    # Positive control: one criterion 5 margins off is shown different after Holm in most studies (0.84 of
    # 50; never deciding: never).
    real = holm_family_rates(21, 2, 5, ALPHA, 30, seed=6, shift=5.0, shifted=1)
    assert real["holm"] >= 0.6 and real["never"] < 0.6


@pytest.mark.parametrize("depth", [262.0, 23.68])
def test_a_whole_adaptive_study_rarely_accepts_a_p_that_loses_the_margin(depth: float) -> None:
    # Contrast: on the same seeds the old rule accepted such a p in 35% (collapses to 262) and 53% (to the
    # random return) of adaptive studies.
    studies = 150
    r = adaptive_rates(1.0, depth, studies, seed=11)
    assert r["new"] <= bound(ALPHA, studies)
    assert r["old"] - 3 * math.sqrt(r["old"] * (1 - r["old"]) / studies) > bound(ALPHA, studies), r
    # What the default plan (5 + 5 per wave up to 20 seeds, alpha 0.05 over 4 looks) can never settle: an
    # equal p with every seed at the cap needs 44 seeds at alpha' 0.0125, so it is accepted in no study
    # (this is the ceiling guard's price, not an error; docs/analysis.md, "Ceilings").
    assert adaptive_rates(0.0, depth, 20, seed=12)["new"] == 0.0
    # Positive control on a plan that can: 10 seeds, then 20 more per wave up to 50 (3 looks, alpha' 0.0167,
    # 41 seeds at the cap needed). An equal p is accepted in every study, one that loses the margin in at most
    # alpha of them.
    plan = dict(initial=10, step=20, most=50)
    accepted = adaptive_rates(0.0, depth, 30, seed=13, rules=NEW_AND_NEVER, **plan)
    assert accepted["new"] == 1.0 and accepted["never"] == 0.0
    assert adaptive_rates(1.0, depth, 100, seed=14, rules=NEW_AND_NEVER, **plan)["new"] <= bound(ALPHA, 100)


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
