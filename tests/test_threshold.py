"""study.threshold on synthetic metric histories whose answer is known by construction."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from study.threshold import (
    AgreementCriteria, History, RunKey, ThresholdError, ThresholdWarning, Verdict, analyse, iqm, variability,
)
from trainables.ppo.metrics import ENTROPY, EVAL_RETURN, KL, STABILITY_METRICS

PS = (1.0, 0.9, 0.8, 0.75, 0.7, 0.65, 0.5)
ENV = "Synth-v0"
T = 60  # updates per run; the stability window (last half) holds 30


def no_change(p: float) -> float:
    return 0.0


def synthetic_runs(
    seed: int,
    *,
    ps: tuple[float, ...] = PS,
    n_seeds: int = 5,
    entropy_drift: Callable[[float], float] = no_change,
    kl_noise: Callable[[float], float] = lambda p: 1.0,
    level_shift: Callable[[float], float] = no_change,
    return_drop: Callable[[float], float] = no_change,
) -> dict[RunKey, dict[str, History]]:
    """Every metric = slow trend + per-seed offset (SD 0.02) + white noise (SD 0.05, varying 5% by seed).

    entropy_drift(p): entropy gains a ramp reaching that value at the end of training (the paper's
    "entropy drifting"); kl_noise(p) multiplies KL's noise SD; level_shift(p) shifts every metric's
    level; return_drop(p) subtracts that fraction of the return (base return about 100).
    """
    rng = np.random.default_rng(seed)
    steps = np.arange(1, T + 1) * 1000.0
    ramp = np.linspace(0.0, 1.0, T)
    runs: dict[RunKey, dict[str, History]] = {}
    for p in ps:
        for s in range(n_seeds):
            metrics = {}
            for metric in STABILITY_METRICS:
                noise_sd = 0.05 * (1.0 + 0.05 * rng.normal()) * (kl_noise(p) if metric == KL else 1.0)
                offset = rng.normal(0.0, 0.02) + level_shift(p)
                values = 1.0 - 0.5 * ramp + offset + rng.normal(0.0, noise_sd, T)
                if metric == ENTROPY:
                    values = values + entropy_drift(p) * ramp
                if metric == EVAL_RETURN:
                    values = 100.0 * values * (1.0 - return_drop(p))
                metrics[metric] = History(steps, values)
            runs[RunKey(ENV, p, s)] = metrics
    return runs


def drift_below_07(p: float) -> float:
    return 0.5 if p < 0.7 else 0.0


@pytest.mark.parametrize(("seed", "sign"), [(0, 1.0), (1, -1.0)])
def test_entropy_drift_below_07_gives_p_star_07_with_entropy_breaking_first(seed: int, sign: float) -> None:
    env = analyse(synthetic_runs(seed, entropy_drift=lambda p: sign * drift_below_07(p))).envs[ENV]
    assert env.p_star == 0.7
    assert env.breaking_p == 0.65
    assert env.first_breaking == (ENTROPY,)
    assert not env.limited_by_data
    level = env.verdicts[(0.5, ENTROPY)].comparisons[0]
    assert level.criterion == "level" and level.verdict is Verdict.DISAGREES
    # The drift is clearly past the margin, in its own direction (the level test is two-sided).
    near_edge = level.ci_low if sign > 0 else -level.ci_high
    assert near_edge > level.margin > 0
    for p in (0.9, 0.8, 0.75, 0.7):
        assert all(env.verdicts[(p, m)].verdict is Verdict.AGREES for m in STABILITY_METRICS)


def test_noise_within_tolerance_does_not_move_p_star() -> None:
    # Every p < 1 is shifted by half a seed SD on every metric, KL is 10% noisier, the return 2% lower.
    # Eight independent studies, because one lucky draw would prove little.
    for seed in range(20, 28):
        runs = synthetic_runs(seed, entropy_drift=drift_below_07, kl_noise=lambda p: 1.1 if p < 1 else 1.0,
                              level_shift=lambda p: 0.01 if p < 1 else 0.0,
                              return_drop=lambda p: 0.02 if p < 1 else 0.0)
        env = analyse(runs).envs[ENV]
        assert (env.p_star, env.first_breaking) == (0.7, (ENTROPY,)), f"study seed {seed}"


def test_same_distribution_agrees_everywhere() -> None:
    for seed in range(30, 36):
        env = analyse(synthetic_runs(seed)).envs[ENV]
        assert env.p_star == 0.5, f"study seed {seed}"
        assert env.breaking_p is None and env.first_breaking == ()
        assert all(abs(v.effect) < 1 for v in env.verdicts.values())


def test_kl_noisier_below_08_is_detected_as_variability() -> None:
    env = analyse(synthetic_runs(5, kl_noise=lambda p: 3.0 if p < 0.8 else 1.0)).envs[ENV]
    assert env.p_star == 0.8
    assert env.first_breaking == (KL,)
    var = env.verdicts[(0.75, KL)].comparisons[1]
    assert var.criterion == "variability" and var.verdict is Verdict.DISAGREES
    assert var.delta == pytest.approx(np.log(3.0), abs=0.2)


def test_return_is_one_sided_higher_agrees_lower_does_not() -> None:
    runs = synthetic_runs(6, return_drop=lambda p: {0.9: -0.3, 0.8: 0.3}.get(p, 0.0))
    env = analyse(runs).envs[ENV]
    assert env.verdicts[(0.9, EVAL_RETURN)].verdict is Verdict.AGREES  # 30% better
    assert env.verdicts[(0.8, EVAL_RETURN)].verdict is Verdict.DISAGREES  # 30% worse
    assert env.p_star == 0.9 and env.first_breaking == (EVAL_RETURN,)


def test_missing_baseline_is_a_clear_error() -> None:
    runs = synthetic_runs(0, ps=(0.9, 0.5), n_seeds=2)
    with pytest.raises(ThresholdError, match=r"env 'Synth-v0': no baseline runs with p = 1; "
                                             r"found p = 0\.9, 0\.5"):
        analyse(runs)


def test_single_seed_warns_and_gives_insufficient_data() -> None:
    with pytest.warns(ThresholdWarning, match=r"CIs need >= 2 seeds"):
        result = analyse(synthetic_runs(0, n_seeds=1))
    env = result.envs[ENV]
    assert {v.verdict for v in env.verdicts.values()} == {Verdict.INSUFFICIENT}
    assert env.p_star == 1.0 and env.breaking_p == 0.9 and env.limited_by_data
    assert any(">= 2 seeds" in w for w in result.warnings)


def test_one_p_with_one_seed_stops_the_walk_there() -> None:
    runs = {k: v for k, v in synthetic_runs(7).items() if not (k.p == 0.75 and k.seed > 0)}
    with pytest.warns(ThresholdWarning, match=r"p=0\.75: 1"):
        env = analyse(runs).envs[ENV]
    assert env.verdicts[(0.75, KL)].verdict is Verdict.INSUFFICIENT
    assert env.p_star == 0.8 and env.breaking_p == 0.75 and env.limited_by_data


def test_metric_missing_everywhere_is_named_in_the_error() -> None:
    runs = {k: {m: h for m, h in v.items() if m != KL} for k, v in synthetic_runs(0, n_seeds=2).items()}
    with pytest.raises(ThresholdError, match=r"metric 'kl' is missing from every run"):
        analyse(runs)


def test_metric_missing_from_one_run_warns_and_uses_the_other_seeds() -> None:
    runs = synthetic_runs(8)
    del runs[RunKey(ENV, 0.9, 2)][ENTROPY]
    with pytest.warns(ThresholdWarning, match=r"p=0\.9 seed=2: metric\(s\) 'entropy' missing"):
        env = analyse(runs).envs[ENV]
    assert env.verdicts[(0.9, ENTROPY)].comparisons[0].n_p == 4


def test_run_stopped_early_is_left_out_of_final_windows() -> None:
    runs = synthetic_runs(9)
    short = RunKey(ENV, 0.8, 0)
    runs[short] = {m: History(h.steps[:20], h.values[:20]) for m, h in runs[short].items()}
    with pytest.warns(ThresholdWarning, match=r"p=0\.8 seed=0: no 'kl', .*'eval_return' values in "
                                              r"the final window \(run ends at 20000 of 60000"):
        env = analyse(runs).envs[ENV]
    assert env.verdicts[(0.8, EVAL_RETURN)].comparisons[0].n_p == 4


def test_analysis_is_reproducible() -> None:
    runs = synthetic_runs(10, entropy_drift=drift_below_07)
    a, b = analyse(runs).envs[ENV], analyse(runs).envs[ENV]
    assert [c for v in a.verdicts.values() for c in v.comparisons] == \
        [c for v in b.verdicts.values() for c in v.comparisons]


def test_iqm_and_variability_by_hand() -> None:
    # Sorted: 0 1 2 3 4 5 6 100; trimming a quarter from each end keeps 2 3 4 5.
    assert iqm(np.array([100.0, 0, 1, 2, 3, 4, 5, 6])) == pytest.approx(3.5)
    # diff of [0, 1, 3, 6] = [1, 2, 3]: std (ddof=1) 1, divided by sqrt(2).
    assert variability(np.array([0.0, 1.0, 3.0, 6.0])) == pytest.approx(1 / np.sqrt(2))
    # A steep trend barely changes the noise estimate (first differences remove it).
    noise = np.random.default_rng(0).normal(0.0, 0.1, 2000)
    assert variability(np.linspace(0.0, 50.0, 2000) + noise) == pytest.approx(variability(noise), rel=0.01)


def test_criteria_are_validated() -> None:
    with pytest.raises(ValueError, match=r"seed_tol must be >= 0"):
        AgreementCriteria(seed_tol=-1.0)
    with pytest.raises(ValueError, match=r"return_window must be in \(0, 1\]"):
        AgreementCriteria(return_window=0.0)
