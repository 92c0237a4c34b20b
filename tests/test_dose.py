"""The dose-response analysis (analysis/dose.py): its fits, its fixed sequences, and seeded calibration on
worlds resampled from a committed study's real p = 1 seeds (benchmarks/dose_calibration.py has the full
tables). Bound for a rate whose true value is at most r, from N studies: r + 3 sqrt(r (1 - r) / N).
Each calibration test also runs the rule it guards against on the same samples and shows it fails."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from analysis.criteria import SCALE_DIFFERENCE, SCALE_RATIO, CriterionSpec
from analysis.dose import (
    MODELS, DoseError, different_from_lowest, env_dose, fit_criterion, metric_dose, tolerated_drop,
)
from analysis.model import Harm, Verdict
from benchmarks.dose_calibration import P_GRID, SHAPES, baseline_values, draw_world, rates, true_tolerated

ROOT = Path(__file__).resolve().parents[1]
ALPHA = 0.05


def committed_baseline(name: str, seeds: int) -> dict:
    """A committed study's real p = 1 seeds per criterion, at most its first ``seeds`` values (in seed order;
    skips where results/ has no archive): the seeds the figures in these tests were measured on, so an
    extension of the committed study, which adds seeds after them, leaves the worlds as they were (exactly
    for the criteria with a value at every seed, which the tests here use)."""
    if not (ROOT / "results" / name / "archive" / "manifest.json").is_file():
        pytest.skip(f"no committed {name} archive")
    return {key: (spec_, x[:seeds]) for key, (spec_, x) in baseline_values(name).items()}


def bound(rate: float, studies: int) -> float:
    return rate + 3.0 * math.sqrt(rate * (1.0 - rate) / studies)


def spec(harm: Harm = Harm.BOTH, margin: float = 1.0, scale: str = SCALE_DIFFERENCE, **kw) -> CriterionSpec:
    return CriterionSpec("entropy", "level_tail", "tail", scale, harm, margin, **kw)


def world(effect, n: int = 10, sd: float = 0.3, seed: int = 0) -> dict[float, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {p: rng.normal(effect(1.0 - p), sd, n) for p in P_GRID}


# -- the fixed sequences -------------------------------------------------------------------------------

def test_tolerated_drop_stops_at_the_first_dose_not_shown_inside() -> None:
    doses = (0.1, 0.2, 0.3, 0.4)
    low = (-0.5, -0.5, -1.5, -0.5)  # 0.3 not inside: 0.4 is not claimed though its bound is inside
    high = (0.5, 0.5, 0.5, 0.5)
    assert tolerated_drop(doses, low, high, 1.0, Harm.BOTH) == 0.2
    assert tolerated_drop(doses, low, high, 1.0, Harm.INCREASE) == 0.4  # only the upper side counts
    assert tolerated_drop(doses, (-2.0,) * 4, high, 1.0, Harm.BOTH) == 0.0


def test_different_walks_up_from_the_lowest_p_and_stops_at_the_first_failure() -> None:
    doses = (0.1, 0.2, 0.3, 0.5)
    low = (-0.2, 1.2, 0.5, 2.0)  # 0.5 shown beyond, 0.3 not: 0.2 is not claimed
    high = (0.3, 2.0, 1.5, 3.0)
    assert different_from_lowest(doses, low, high, 1.0, Harm.BOTH) == 0.5
    low = (-0.2, 1.2, 1.1, 2.0)
    assert different_from_lowest(doses, low, high, 1.0, Harm.BOTH) == 0.8
    assert different_from_lowest(doses, low, high, 1.0, Harm.DECREASE) is None


# -- the fit ---------------------------------------------------------------------------------------------

def test_a_hockey_stick_is_fitted_as_one_and_located() -> None:
    # No effect up to d = 0.2, then 10 margins per unit d: the hockey stick takes most of the weight, its
    # change point lands near 0.2, the crossing near 0.3, and the tolerated drop is 0.25.
    r = fit_criterion(spec(), world(lambda d: max(0.0, d - 0.2) * 10.0, n=20, sd=0.1), ALPHA)
    weights = {m.name: m.weight for m in r.models}
    hockey = next(m for m in r.models if m.name == "hockey")
    assert max(weights, key=weights.get) in ("hockey", "sigemax") and weights["hockey"] > 0.2, weights
    assert abs(hockey.theta - 0.2) < 0.03, hockey
    assert r.crossing is not None and abs(r.crossing - 0.3) < 0.03, r.crossing
    assert r.tolerated_drop == 0.25 and r.p_model == 0.75
    assert r.verdicts[-1] is Verdict.DIFFERENT and r.p_different is not None and r.p_different <= 0.65
    assert r.lack_of_fit_p > 0.01


def test_a_line_fits_a_line_and_lack_of_fit_flags_a_jump() -> None:
    line = fit_criterion(spec(), world(lambda d: 2.0 * d, n=20, sd=0.1, seed=1), ALPHA)
    assert line.lack_of_fit_p > 0.01
    assert np.allclose(line.effect, 2.0 * np.array(line.doses), atol=0.1)
    # A zig-zag no shape has: the best shape's lack of fit is rejected.
    zig = fit_criterion(spec(), world(lambda d: 0.8 * (round(d * 20) % 2), n=20, sd=0.05, seed=2), ALPHA)
    assert zig.lack_of_fit_p < 0.001


def test_a_ratio_criterion_is_judged_on_the_log_of_the_mean_ratio() -> None:
    rng = np.random.default_rng(3)
    values = {p: rng.normal(1.0, 0.05, 10) * math.exp(0.5 * (1.0 - p)) for p in P_GRID}
    r = fit_criterion(spec(scale=SCALE_RATIO, margin=math.log(1.5)), values, ALPHA)
    assert np.allclose(r.effect, 0.5 * np.array(r.doses), atol=0.05)


def test_the_ceiling_guard_is_kept_for_seeds_at_a_return_cap() -> None:
    from analysis.criteria import Ceiling
    values = {p: np.full(10, 500.0) for p in P_GRID}
    capped = spec(Harm.DECREASE, margin=47.6, sd_floor=2.4, ceiling=Ceiling(500.0, 490.0, 2.4))
    r = fit_criterion(capped, values, ALPHA)
    # 10 seeds at the cap cannot exclude 26% collapsing: nothing is shown inside (the pairwise guard's
    # reason), while without the cap every dose would be.
    assert r.tolerated_drop == 0.0
    assert fit_criterion(spec(Harm.DECREASE, margin=47.6, sd_floor=2.4), values, ALPHA).tolerated_drop == 0.5
    # A baseline with seeds below the cap (so the tied-cap guard, which takes each p's pairwise interval,
    # is not what holds the bound) and every p below 1 at the cap: the model's own ceiling guard still
    # keeps every dose from being shown inside.
    untied = {p: (np.array([500.0] * 7 + [470.0, 480.0, 490.0]) if p == 1.0 else np.full(10, 500.0)) for p in P_GRID}
    assert fit_criterion(capped, untied, ALPHA).tolerated_drop == 0.0
    assert fit_criterion(spec(Harm.DECREASE, margin=47.6, sd_floor=2.4), untied, ALPHA).tolerated_drop == 0.5


def test_bad_input_gets_a_clear_error_or_not_decidable() -> None:
    with pytest.raises(DoseError, match="alpha"):
        fit_criterion(spec(), world(lambda d: 0.0), 0.7)
    with pytest.raises(DoseError, match="subset"):
        fit_criterion(spec(), world(lambda d: 0.0), ALPHA, models=("cubic",))
    no_base = {p: v for p, v in world(lambda d: 0.0).items() if p < 1.0}
    assert "baseline" in fit_criterion(spec(), no_base, ALPHA).not_decidable
    assert fit_criterion(spec(not_decidable="no tail window"), world(lambda d: 0.0), ALPHA).not_decidable
    assert "needs >= 2" in fit_criterion(spec(), {1.0: np.zeros(5), 0.9: np.ones(5)}, ALPHA).not_decidable


def test_per_metric_and_all_metric_take_the_most_restrictive() -> None:
    values = {("entropy", "level_tail"): (spec(), world(lambda d: 0.0, seed=4)),
              ("entropy", "variability_tail"): (
                  CriterionSpec("entropy", "variability_tail", "tail", SCALE_DIFFERENCE, Harm.INCREASE, 1.0),
                  world(lambda d: max(0.0, d - 0.2) * 10.0, sd=0.1, seed=5)),
              ("kl", "level_tail"): (CriterionSpec("kl", "level_tail", "tail", SCALE_DIFFERENCE, Harm.BOTH, 1.0),
                                     world(lambda d: 0.0, seed=6))}
    env = env_dose("E", values, ALPHA, ("entropy", "kl"))
    assert env.per_metric["entropy"].criterion == "variability_tail"
    assert env.per_metric["entropy"].p_model == pytest.approx(0.75)
    assert env.per_metric["kl"].p_model == pytest.approx(0.5)
    assert env.metric == "entropy" and env.p_model == pytest.approx(0.75)
    assert metric_dose("x", [fit_criterion(spec(not_decidable="why"), {}, ALPHA)]).p_model is None


# -- calibration on real seeds --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def hopper() -> dict:
    return committed_baseline("hopper", 20)


@pytest.fixture(scope="module")
def acrobot() -> dict:
    return committed_baseline("acrobot", 30)


@pytest.mark.parametrize("criterion", [("entropy", "level_tail"), ("eval_return", "final_return")])
def test_the_bound_keeps_the_tolerated_drop_error_where_the_point_estimate_does_not(hopper, criterion) -> None:
    # Hopper-v5's real p = 1 seeds resampled into every p (20 at 1 and 0.9, 5 below), no effect up to
    # d = 0.2, then one margin at d = 0.25: the tolerated drop must not pass 0.2 more than alpha. The same
    # rule on the point estimate passes it in about half the studies.
    spec_, base = hopper[criterion]
    studies = 150
    r = rates(spec_, base, "hockey@0.2", 20, 5, ALPHA, studies, seed=21, resamples=150)
    assert r["truth"] == 0.2
    assert r["past"] <= bound(ALPHA, studies), r
    assert r["past_point"] > 0.3, r
    # Positive control: the true tolerated drop is found (the mean is near 0.2) and more often than the
    # pairwise walk's, and the lowest p (4 margins) is shown different. (Means: entropy 0.174 against the walk's
    # 0.146, return 0.168 against 0.133; before the profile guard 0.180 and 0.172.)
    assert r["tolerated"] > 0.165 and r["tolerated"] > r["pairwise"] + 0.02, r
    assert r["different"] > 0.9, r


def test_the_hockey_stick_is_needed_on_a_hockey_stick_world(hopper) -> None:
    # No effect up to d = 0.2, then steep (1 margin at 0.25), 20 seeds at every p: with the hockey stick the
    # crossing's interval (level 1 - 2 alpha = 0.9) holds the true crossing 0.25 and the tolerated drop is
    # the true 0.2; the minimal set without it (linear, power, emax) smooths the change point into
    # the doses before it: the interval misses the crossing in most studies and the drop is lost. (The
    # sigmoid Emax of MODELS also bends sharply; benchmarks/dose_calibration.py has it.)
    spec_, base = hopper[("entropy", "level_tail")]
    studies = 60
    with_h = rates(spec_, base, "hockey@0.2", 20, 20, ALPHA, studies, seed=23, models=("linear", "power", "emax",
                                                                                       "hockey"), resamples=150)
    without = rates(spec_, base, "hockey@0.2", 20, 20, ALPHA, studies, seed=23, models=("linear", "power", "emax"),
                    resamples=150)
    assert with_h["crossing"] == 0.25
    assert with_h["covered"] >= 0.9 - 3.0 * math.sqrt(0.09 / studies), with_h
    assert without["covered"] < 0.5, without
    assert with_h["tolerated"] > without["tolerated"] + 0.02, (with_h, without)
    assert with_h["past"] <= bound(ALPHA, studies)
    assert "hockey" in MODELS


def test_a_flat_world_is_located_below_the_grid_and_not_called_different(hopper) -> None:
    spec_, base = hopper[("entropy", "level_tail")]
    r = rates(spec_, base, "flat", 20, 5, ALPHA, 60, seed=22, resamples=150)
    assert r["different"] <= bound(ALPHA, 60) and r["tolerated"] > r["pairwise"], r
    assert true_tolerated(SHAPES["flat"]) == 0.5


# -- "different": per-criterion fixed sequences from the lowest p upward ----------------------------------

P_BELOW = (0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5)


def _family_study(rng: np.random.Generator, effect, alpha: float):
    """One study's verdicts: every metric with two level criteria at every p (5 seeds, 20 at p = 1 and
    0.9), the true difference effect(p, metric, index) margins; and the old rule's (Holm over all)."""
    from analysis.criteria import judge
    from analysis.model import MetricVerdict
    from analysis.statistics import holm
    from analysis.walk import different_sequence, metric_verdict
    from trainables.ppo.metrics import STABILITY_METRICS

    verdicts: dict[tuple[float, str], MetricVerdict] = {}
    for p in P_BELOW:
        n = 20 if p == 0.9 else 5
        for m in STABILITY_METRICS:
            results = tuple(judge(CriterionSpec(m, f"level_{w}", w, SCALE_DIFFERENCE, Harm.BOTH, 1.0),
                                  effect(p, m, i) + rng.standard_normal(n), rng.standard_normal(20), alpha,
                                  plan=False) for i, w in enumerate(("tail", "learning")))
            verdicts[(p, m)] = metric_verdict(m, p, results)
    rejected, size = different_sequence(P_BELOW, verdicts, alpha)
    keys = [(p, m, i) for (p, m), v in verdicts.items() for i, c in enumerate(v.criteria)]
    old = holm([verdicts[(p, m)].criteria[i].p_value for p, m, i in keys], alpha)
    return rejected, {k for k, r in zip(keys, old) if r}, size


def test_the_fixed_sequence_keeps_the_family_error_and_finds_the_lowest_p_more_often() -> None:
    rng = np.random.default_rng(31)
    studies = 150
    # Null: every criterion of every p exactly at its margin (the least favourable truth for "different"),
    # and a world where one criterion truly differs at the lowest p (3 margins) while its next p sits on
    # the edge: a rejection anywhere but (0.5, kl, 0) is a false one.
    def edge(p, m, i):
        return 1.0

    def one(p, m, i):
        return 4.0 if (p, m, i) == (0.5, "kl", 0) else 1.0

    false_new = false_old = found_new = found_old = 0
    for s in range(studies):
        new, old, size = _family_study(rng, edge if s % 2 == 0 else one, ALPHA)
        assert size == 84
        truth = set() if s % 2 == 0 else {(0.5, "kl", 0)}
        false_new += bool(new - truth)
        false_old += bool(old - truth)
        if s % 2:
            found_new += (0.5, "kl", 0) in new
            found_old += (0.5, "kl", 0) in old
    half = studies // 2
    assert false_new / studies <= bound(ALPHA, studies), false_new
    assert false_old / studies <= bound(ALPHA, studies)
    # Positive control: the lowest p's 3-margin difference with 5 seeds is found more often than by Holm
    # over all 84 tests (which then needs p < alpha / 84).
    assert found_new / half > found_old / half + 0.15, (found_new, found_old)


# Two guards of the bound, each shown on real seeds where the rule before it goes past the true tolerated
# drop more than alpha' + 3 SE, same worlds and resamples for both rules:
# - plausible shapes (``old``: bounds from the average alone). Hopper-v5's returns, a concave effect
#   (sqrt(d / 0.2) margins: 1 M at d = 0.2, steepest at small d), 20 seeds at every p. Power (k >= 1) and the
#   hockey stick both fall back to the line on such a world, so the AIC average leans to the chord (-0.81 M
#   at d = 0.2 noise-free, the truth -1 M) and the bootstrap, which redoes the same averaging, cannot see
#   it: the average alone passes 0.15 in about 3.6 x alpha' of studies (docs/analysis.md). Positive
#   control: 0.018 located against the walk's 0.0095, about 3 SE of the difference (0.039 before the
#   profile guard, whose price is largest on concave worlds).
# - profile (``before_profile``: each shape's best fit alone). Acrobot-v1's entropy learning-window
#   variability (seed SD 2.3 margins), a cubic effect ((d / 0.3)^3: 1 M at d = 0.3, truly tolerated 0.25).
#   Noise makes the arms at 0.35 and 0.5 steep in some studies; a steeper power or a later change point
#   then wins, puts d = 0.3 near 0 and the bootstrap, centred on that fit, repeats it: 0.050 of these 400
#   studies go past (0.02-0.05 over three seeds of 400; the benchmark's 400 at 200 resamples 0.055); every
#   parameter value within PROFILE_DELTA of the best AIC as a plausible shape keeps it at 0.0025 (0.0025-0.01
#   over the three seeds). Positive control: 0.130 located against the walk's 0.023 (the noisy arms leave
#   the walk little), and the lowest p (9 margins) shown different.
GUARD_CASES = {
    "plausible-shapes": dict(env="hopper", criterion=("eval_return", "final_return"), shape="concave", studies=300,
                             seed=24, before="past_old", min_tolerated=0.015, ahead=0.005, min_different=0.0),
    "profile": dict(env="acrobot", criterion=("entropy", "variability_learning"), shape="convex", studies=400,
                    seed=1, before="past_before_profile", min_tolerated=0.1, ahead=0.08, min_different=0.95),
}


@pytest.mark.parametrize("guard", list(GUARD_CASES))
def test_each_guard_keeps_alpha_on_real_seeds_where_the_rule_before_it_does_not(guard, request) -> None:
    case = GUARD_CASES[guard]
    spec_, base = request.getfixturevalue(case["env"])[case["criterion"]]
    alpha, studies, before = 0.0125, case["studies"], case["before"]
    r = rates(spec_, base, case["shape"], 20, 20, alpha, studies, seed=case["seed"], resamples=100,
              old=before == "past_old", before_profile=before == "past_before_profile")
    assert r["truth"] == true_tolerated(SHAPES[case["shape"]])
    assert r["past"] <= bound(alpha, studies), r
    assert r[before] > bound(alpha, studies), r
    assert r["tolerated"] > case["min_tolerated"] and r["tolerated"] > r["pairwise"] + case["ahead"], r
    assert r["different"] >= case["min_different"], r


# -- a baseline tied at a return cap ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def cartpole() -> dict:
    return committed_baseline("cartpole", 35)


def test_a_baseline_tied_at_the_cap_claims_nothing_the_pairwise_comparison_would_not(cartpole) -> None:
    # CartPole-v1's real p = 1 seeds all sit at the 500 cap, so a world drawn from them has no seed noise:
    # each p's seeds are 500 minus the same effect. On a concave drop (sqrt(d / 0.2) margins, outside the
    # candidate shapes; truly tolerated d 0.15) with 20 seeds at every p, the bound without the tied-cap
    # guard claims d = 0.2 inside in every study; with it, at most alpha often, on the same worlds and
    # bootstrap seeds. Positive control: the lowest p (about 1.6 margins below) is still shown different.
    spec_, base = cartpole[("eval_return", "final_return")]
    c = spec_.ceiling
    assert c is not None and np.all(base >= c.bound - c.tolerance), base
    truth = true_tolerated(SHAPES["concave"])
    assert truth == 0.15
    rng = np.random.default_rng(41)
    studies, past, past_before, different, covered, covered_before, past_tied_only = 30, 0, 0, 0, 0, 0, 0
    crossing = 0.2  # the concave world reaches one margin at d = 0.2

    def covers(interval: tuple) -> bool:
        lo, hi = interval
        return lo is not None and lo <= crossing + 1e-9 and hi is not None and crossing <= hi + 1e-9

    for i in range(studies):
        world = draw_world(spec_, base, SHAPES["concave"], rng, 20, 20)
        rule = fit_criterion(spec_, world, ALPHA, resamples=100, seed=i)
        before = fit_criterion(spec_, world, ALPHA, resamples=100, seed=i, tied_cap_guard=False,
                               floor_guard=False)
        # Either guard alone holds here (the floor guard came later and also covers a tied baseline):
        # the tied-cap guard without the floor guard, so that each is shown to work.
        tied_only = fit_criterion(spec_, world, ALPHA, resamples=100, seed=i, floor_guard=False)
        past_tied_only += tied_only.tolerated_drop > truth + 1e-9
        past += rule.tolerated_drop > truth + 1e-9
        past_before += before.tolerated_drop > truth + 1e-9
        different += rule.p_different is not None
        covered += covers(rule.crossing_interval)
        covered_before += covers(before.crossing_interval)
    assert past / studies <= bound(ALPHA, studies), (past, studies)
    assert past_tied_only / studies <= bound(ALPHA, studies), (past_tied_only, studies)
    assert past_before / studies > 0.8, (past_before, studies)
    assert different / studies > 0.9, (different, studies)
    # The crossing's interval: the guarded bracket holds the true crossing where the bootstrap's
    # percentiles (their spread only the resolution floor's) never did.
    assert covered / studies > 0.9, (covered, studies)
    assert covered_before / studies < 0.1, (covered_before, studies)


@pytest.mark.parametrize("criterion, studies", [(("entropy", "variability_tail"), 20),
                                                (("value_bias", "level_tail"), 40)])
def test_a_spread_below_the_sd_floor_gives_no_bound_finer_than_the_floor(hopper, criterion, studies) -> None:
    # Hopper-v5's real p = 1 seeds: every seed's entropy variability sits on one value (the floor), and its
    # value_bias spreads 0.012 margins. The bootstrap resamples that spread, so without the floor guard the
    # bounds are (nearly) zero-width and a concave drop, which no candidate shape fits exactly, passes
    # d = 0.2 (1 margin there; truly tolerated 0.15) in most studies. With the guard the bound keeps the
    # pairwise interval's resolution: at most alpha, on the same worlds and bootstrap seeds. Positive
    # control: the tolerated drop still reaches the true one (0.15) in most studies, and the lowest p is
    # shown different.
    spec_, base = hopper[criterion]
    assert spec_.sd_floor > 0 and np.std(base, ddof=1) < spec_.sd_floor, (np.std(base, ddof=1), spec_.sd_floor)
    truth = true_tolerated(SHAPES["concave"])
    rng = np.random.default_rng(43)
    past = past_before = reached = different = 0
    for i in range(studies):
        world = draw_world(spec_, base, SHAPES["concave"], rng, 20, 20)
        rule = fit_criterion(spec_, world, ALPHA, resamples=100, seed=i)
        before = fit_criterion(spec_, world, ALPHA, resamples=100, seed=i, floor_guard=False)
        past += rule.tolerated_drop > truth + 1e-9
        past_before += before.tolerated_drop > truth + 1e-9
        reached += abs(rule.tolerated_drop - truth) < 1e-9
        different += rule.p_different is not None
    assert past / studies <= bound(ALPHA, studies), (past, studies)
    assert past_before / studies > 0.1, (past_before, studies)
    assert reached / studies > 0.8, (reached, studies)
    assert different / studies > 0.9, (different, studies)

