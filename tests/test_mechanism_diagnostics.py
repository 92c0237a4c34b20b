"""The mechanism diagnostics on synthetic gradients with known answers: per-transition gradients
g_t = G + u_t whose noise u_t is an AR(1) process in time with correlation rho between neighbours
(independent coordinates, marginal covariance Sigma), as the paper's premise has them.

Known answers, per rollout of N transitions cut into minibatches / blocks of b:

- the noise of a minibatch of b consecutive transitions, b Var(block mean) = tr(Sigma) deff_b, with
  deff_b = 1 + 2 sum_{k<b} (1 - k / b) rho^k, so the contiguous-block noise scale is
  tr(Sigma) deff_b / |G|^2 and the design effect (block trace / random trace) is deff_b;
- random minibatches see tr(Sigma) only: their B_simple is tr(Sigma) / |G|^2 without correlation, and
  far below the block value with it (the defect the block estimate fixes);
- the mean cosine at lag k tends to (|G|^2 + rho^k tr(Sigma)) / (|G|^2 + tr(Sigma)) for many
  coordinates, over random pairs to the mean of that over their lags.

Estimates pool 20 rollouts by ratio of means (``pooled_noise_scale``) and must be within 20% of the
truth (the issue's criterion); the printed lines (``pytest -s``) are the closing note's table.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from trainables.ppo import metrics as M
from trainables.ppo.diagnostics import (block_bounds, gradient_noise_stats, leave_one_out_cosine, median_noise_scale,
                                        per_transition_cosines, pooled_noise_scale, transition_pairs)

N, P, MINIBATCH, ROLLOUTS = 1400, 200, 96, 20
TRACE = 57.0  # tr(Sigma) with |G|^2 = 1: B_simple 57, as in the example (2,222 at rho 0.95, b -> inf)


def ar1_gradients(rng: np.random.Generator, rho: float, mean: np.ndarray) -> np.ndarray:
    """(N, P): mean + AR(1) noise, stationary, marginal variance TRACE / P per coordinate."""
    shocks = rng.standard_normal((N, P)) * math.sqrt(TRACE / P)
    noise = np.empty_like(shocks)
    noise[0] = shocks[0]
    scale = math.sqrt(1.0 - rho ** 2)
    for t in range(1, N):
        noise[t] = rho * noise[t - 1] + scale * shocks[t]
    return mean + noise


def design_effect(rho: float, b: int) -> float:
    k = np.arange(1, b)
    return float(1.0 + 2.0 * np.sum((1.0 - k / b) * rho ** k))


def simulate(rho: float, seed: int) -> list[dict[str, float]]:
    rng = np.random.default_rng(seed)
    mean = rng.standard_normal(P)
    mean /= np.linalg.norm(mean)  # |G|^2 = 1
    sizes = np.array([min(MINIBATCH, N - s) for s in range(0, N, MINIBATCH)])
    bounds = block_bounds(sizes)
    outs = []
    for update in range(ROLLOUTS):
        x = ar1_gradients(rng, rho, mean)
        order = rng.permutation(N)
        minibatches = np.stack([x[order[a:b]].mean(axis=0) for a, b in bounds])
        blocks = np.stack([x[a:b].mean(axis=0) for a, b in bounds])
        out = gradient_noise_stats(minibatches, sizes, blocks, sizes)
        out.update(per_transition_cosines(x, np.arange(N), seed, update))
        outs.append(out)
    return outs


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.95])
def test_noise_scales_and_design_effect_recover_a_known_correlation(rho: float) -> None:
    outs = simulate(rho, seed=int(rho * 100) + 1)

    def pooled(trace: str, signal: str) -> float:
        return pooled_noise_scale([o[trace] for o in outs], [o[signal] for o in outs])

    random_b = pooled(M.GRAD_NOISE_TRACE, M.GRAD_NOISE_SIGNAL)
    block_b = pooled(M.GRAD_NOISE_TRACE_BLOCKS, M.GRAD_NOISE_SIGNAL_BLOCKS)
    deff = np.mean([o[M.GRAD_NOISE_TRACE_BLOCKS] for o in outs]) / np.mean([o[M.GRAD_NOISE_TRACE] for o in outs])
    true_deff = design_effect(rho, MINIBATCH)
    true_block = TRACE * true_deff
    print(f"rho {rho}: B_simple random {random_b:.1f} (true {TRACE:.0f} for independent draws), blocks "
          f"{block_b:.1f} (true {true_block:.1f}), design effect {deff:.2f} (true {true_deff:.2f})")
    assert block_b == pytest.approx(true_block, rel=0.2)
    assert deff == pytest.approx(true_deff, rel=0.2)
    if rho == 0.0:
        assert random_b == pytest.approx(TRACE, rel=0.2)
    else:  # random minibatches cannot see the correlation: their estimate stays near (or below) tr(Sigma)
        assert random_b < 1.1 * TRACE < true_block


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.95])
def test_lag_cosines_recover_the_correlation_at_each_lag(rho: float) -> None:
    outs = simulate(rho, seed=int(rho * 100) + 2)[:5]
    signal = 1.0
    for k, name in zip(M.TRANSITION_LAGS, M.GRAD_COSINE_LAGS):
        expected = (signal + rho ** k * TRACE) / (signal + TRACE)
        measured = np.mean([o[name] for o in outs])
        # per coordinate products average over P = 200: the spread of a mean cosine is ~0.01
        assert measured == pytest.approx(expected, abs=0.02), (k, measured, expected)
    # Random pairs: the mean over the pairs' own lags of the same curve (a rollout of a strongly correlated
    # process shares a mean offset, so it is not exactly 1 / (1 + TRACE)).
    pairs = transition_pairs(np.arange(N), 7, 0)[M.GRAD_COSINE_RANDOM_PAIRS]
    lags = np.abs(pairs[0] - pairs[1])
    expected = float(np.mean((signal + rho ** lags * TRACE) / (signal + TRACE)))
    assert np.mean([o[M.GRAD_COSINE_RANDOM_PAIRS] for o in outs]) == pytest.approx(expected, abs=0.02)


def test_leave_one_out_cosine_has_a_zero_floor_where_the_old_batch_cosine_had_one_over_root_n() -> None:
    rng = np.random.default_rng(5)
    n, draws = 15, 200
    sizes = np.full(n, 96)
    loo, including = [], []
    for _ in range(draws):
        g = rng.standard_normal((n, 500))  # zero signal: pure noise
        loo.append(leave_one_out_cosine(g, sizes))
        full = g.mean(axis=0)
        including.append(np.mean(g @ full / (np.linalg.norm(g, axis=1) * np.linalg.norm(full))))
    print(f"zero signal, n = {n}: leave-one-out {np.mean(loo):+.4f}, with the minibatch in G "
          f"{np.mean(including):.3f} (1 / sqrt(n) = {1 / math.sqrt(n):.3f})")
    assert abs(np.mean(loo)) < 4 * np.std(loo) / math.sqrt(draws)
    assert np.mean(including) == pytest.approx(1 / math.sqrt(n), rel=0.05)
    same = np.tile(rng.standard_normal(30), (4, 1))
    assert leave_one_out_cosine(same, np.array([5, 5, 5, 4])) == pytest.approx(1.0, abs=1e-12)


def test_undefined_updates_are_counted_not_dropped() -> None:
    traces = [1.0, 1.0, 1.0, 1.0, 1.0]
    signals = [1.0, 0.5, -0.1, 2.0, -0.2]  # two updates whose |G|^2 estimate is <= 0
    assert median_noise_scale(traces, signals) == 2.0  # ratios 1, 2, inf, 0.5, inf
    assert pooled_noise_scale(traces, signals) == pytest.approx(5.0 / 3.2)
    assert pooled_noise_scale([1.0, 1.0], [-1.0, 0.5]) == math.inf


def test_pooling_recovers_a_large_noise_scale_that_the_median_of_defined_updates_misses() -> None:
    # Independent transitions, B_simple = 3,000 > B = 1400 and few coordinates: about a fifth of the
    # single-update signal estimates are <= 0. The pooled estimate's error is ~4% here (1000 updates).
    rng = np.random.default_rng(6)
    P_, big, n, truth = 8, 1400, 15, 3000.0
    mean = rng.standard_normal(P_)
    mean /= np.linalg.norm(mean)
    sigma = math.sqrt(truth / P_)
    traces, signals = [], []
    for _ in range(1000):
        x = mean + sigma * rng.standard_normal((big, P_))
        parts = np.array_split(rng.permutation(big), n)
        out = gradient_noise_stats(np.stack([x[p].mean(axis=0) for p in parts]), np.array([len(p) for p in parts]))
        traces.append(out[M.GRAD_NOISE_TRACE])
        signals.append(out[M.GRAD_NOISE_SIGNAL])
    s = np.array(signals)
    defined = np.array(traces)[s > 0] / s[s > 0]
    undefined = float(np.mean(s <= 0))
    print(f"B_simple {truth:.0f}: pooled {pooled_noise_scale(traces, signals):.0f}, median with +inf "
          f"{median_noise_scale(traces, signals):.0f}, median of the defined only {np.median(defined):.0f} "
          f"({undefined:.0%} undefined)")
    assert undefined > 0.1
    assert pooled_noise_scale(traces, signals) == pytest.approx(truth, rel=0.2)
    assert np.median(defined) < median_noise_scale(traces, signals)


def test_transition_pairs_follow_rollout_time_among_the_used_transitions() -> None:
    times = np.array([0, 1, 2, 4, 5, 9])
    pairs = transition_pairs(times, seed=3, env_steps=1400)
    first, second = pairs["grad_cosine_lag1"]
    assert list(zip(times[first], times[second])) == [(0, 1), (1, 2), (4, 5)]
    first, second = pairs["grad_cosine_lag4"]
    assert list(zip(times[first], times[second])) == [(0, 4), (1, 5), (5, 9)]
    assert "grad_cosine_lag64" not in pairs  # no pair 64 apart
    first, second = pairs[M.GRAD_COSINE_RANDOM_PAIRS]
    assert len(first) == len(times) and (first != second).all()
    again = transition_pairs(times, seed=3, env_steps=1400)[M.GRAD_COSINE_RANDOM_PAIRS]
    assert all((a == b).all() for a, b in zip(again, (first, second)))  # both learners draw the same pairs
