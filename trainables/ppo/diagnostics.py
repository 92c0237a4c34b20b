"""Gradient diagnostics of one update: noise scales, design effect and gradient cosines (docs/metrics.md).

Pure numpy, shared by every learner. The learner computes, at the pre-update parameters, the actor's
policy-loss gradient on each minibatch of the update's first epoch (a partition of the used
transitions), the same gradient on contiguous time blocks of those transitions (same sizes, in rollout
order), and dot products between per-transition gradients; this module turns them into the metrics of
docs/metrics.md. The gradient on all used transitions together, G_B, follows from the minibatch
gradients (:func:`full_gradient`), so no learner needs another backward pass for it and both compute it
the same way.

The noise scale follows McCandlish et al., "An Empirical Model of Large-Batch Training" (2018):
B_simple = tr(Sigma) / |G|^2, with Sigma the per-transition gradient covariance and G the true gradient.
Their Appendix A.1 estimates both from the squared norms of a small and a big batch gradient drawn
independently. Here the minibatches partition the big batch (sampling without replacement from it), so
the estimate uses the finite-population form instead:

- E|g_i - G_B|^2 = (S^2 / b_i) (1 - b_i / B) for a minibatch of b_i of the B kept transitions, so
  tr(Sigma) ~ S^2 = mean_i |g_i - G_B|^2 b_i / (1 - b_i / B);
- E|G_B|^2 = |G|^2 + tr(Sigma) / B, so |G|^2 ~ |G_B|^2 - S^2 / B.

Both treat the kept transitions as independent draws; transitions of one rollout are correlated (the
paper's premise), which makes the true noise of G_B larger than S^2 / B, so |G|^2 is overestimated, and
the spread within one rollout smaller than across rollouts, so tr(Sigma) is underestimated: both make
B_simple an underestimate when that correlation is strong (on AR(1) gradients with correlation 0.95
between neighbours, tests/test_mechanism_diagnostics.py: 22 instead of 57, and 1,775 for contiguous
minibatches).

The contiguous-block estimate (:func:`block_noise_components`) measures what the random minibatches
cannot: the noise of a minibatch of b consecutive transitions. Its trace estimate is b times the variance
of a block gradient, tr(Sigma) x deff_b, with deff_b = 1 + 2 sum_k (1 - k / b) rho_k the design effect
of b consecutive transitions; the ratio of the two trace estimates is that design effect
(``grad_design_effect``). Neighbouring blocks share the correlation across their boundary, so that
estimate also takes the covariance of adjacent blocks into account (method of moments, below);
without it the |G|^2 estimate keeps a part of the correlated noise (at correlation 0.95 the block
noise scale came out 27% low).

A single update's estimate is noisy (n is small) and undefined when its |G|^2 estimate is <= 0; over
updates, use :func:`pooled_noise_scale` (ratio of the mean trace to the mean signal) or
:func:`median_noise_scale` (an undefined update counts as +inf), never the median of the defined ones
alone: leaving them out biases it low.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

# No BLAS call here (no ``@``, ``np.dot``): OpenBLAS threads a dot or gemv of this size and its idle
# threads then spin, taking a second core from a learner meant to hold one (measured: +55 ms of CPU per
# CartPole update on another thread). Elementwise products and reductions stay on the calling thread.

from trainables.ppo import metrics as M


def _cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine of a (n, P) with b (n, P) or (P,); 0 where a norm is 0."""
    dot = np.sum(a * b, axis=-1)
    norms = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    return np.divide(dot, norms, out=np.zeros_like(dot), where=norms > 0)


def _checked(minibatch_grads: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    g = np.asarray(minibatch_grads, dtype=np.float64)
    b = np.asarray(sizes, dtype=np.float64)
    if g.ndim != 2 or b.shape != (g.shape[0],) or g.shape[0] < 1:
        raise ValueError(f"expected minibatch_grads (n, P) with n >= 1 and sizes (n,); got {g.shape}, {b.shape}")
    if not (b >= 1).all():
        raise ValueError(f"every minibatch needs at least one transition; sizes={b.tolist()}")
    return g, b


def full_gradient(minibatch_grads: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """G_B (P,) float64, the policy-loss gradient on all B = sum(sizes) kept transitions, from the
    gradients g_i (n, P) of the n minibatches that partition them and their sizes b_i (n,): the loss is a
    mean over transitions, so G_B = sum_i (b_i / B) g_i exactly. Computed as an elementwise product and a
    reduction, not ``sizes @ g`` (see the note on BLAS above)."""
    g, b = _checked(minibatch_grads, sizes)
    return np.sum(b[:, None] * g, axis=0) / b.sum()


def noise_components(minibatch_grads: np.ndarray, sizes: np.ndarray) -> tuple[float, float]:
    """(tr(Sigma) estimate S^2, |G|^2 estimate) from n >= 2 minibatch gradients (n, P) that partition the
    kept batch and their sizes (n,), with G_B = :func:`full_gradient`; both unbiased for independent
    transitions (module docstring). The |G|^2 estimate can be <= 0 when the signal is small."""
    g, b = _checked(minibatch_grads, sizes)
    full = full_gradient(g, b)
    if g.shape[0] < 2:
        raise ValueError(f"the noise estimate needs at least 2 minibatches, got {g.shape[0]}")
    total = float(b.sum())
    deviation = np.sum((g - full) ** 2, axis=1)
    trace_sigma = float(np.mean(deviation * b / (1.0 - b / total)))
    return trace_sigma, float(np.sum(full * full)) - trace_sigma / total


def _small_matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a (n, m) @ b (m, k) for the small matrices of the block estimate, without BLAS."""
    return np.sum(a[:, :, None] * b[None, :, :], axis=1)


def block_noise_components(block_grads: np.ndarray, sizes: np.ndarray) -> tuple[float, float]:
    """(trace estimate v, |G|^2 estimate) from the gradients (n, P) of n >= 3 contiguous time blocks that
    partition the used transitions in rollout order, and their sizes (n,).

    Model: the block gradient g_j = G + u_j with Cov(u_j) = v / b_j (v = tr(Sigma) x deff_b, the noise of
    b consecutive transitions per transition) and Cov(u_j, u_{j+1}) = kappa / (b_j b_{j+1}) for adjacent
    blocks (the correlation across their shared boundary), none further apart. With d = g - G_B (G_B the
    size-weighted mean), the means over blocks of |d_j|^2 and of d_j . d_{j+1} are linear in (v, kappa)
    with coefficients from the sizes alone; solving those two equations gives unbiased v and kappa, and
    |G|^2 ~ |G_B|^2 - Var(G_B), Var(G_B) = w^T Cov(u) w, w = sizes / B. Without correlation kappa is 0 in
    expectation and v is the random-minibatch estimate's tr(Sigma).
    """
    g, b = _checked(block_grads, sizes)
    n = g.shape[0]
    if n < 3:
        raise ValueError(f"the block noise estimate needs at least 3 blocks, got {n}")
    w = b / b.sum()
    full = np.sum(w[:, None] * g, axis=0)
    d = g - full
    observed = np.array([np.mean(np.sum(d * d, axis=1)), np.mean(np.sum(d[:-1] * d[1:], axis=1))])
    centre = np.eye(n) - w[None, :]  # d = centre @ u
    own = np.diag(1.0 / b)
    adjacent = np.zeros((n, n))
    link = 1.0 / (b[:-1] * b[1:])
    adjacent[np.arange(n - 1), np.arange(1, n)] = link
    adjacent[np.arange(1, n), np.arange(n - 1)] = link
    coefficients = np.empty((2, 2))
    for column, cov in enumerate((own, adjacent)):
        expected = _small_matmul(_small_matmul(centre, cov), centre.T)
        coefficients[:, column] = np.mean(np.diag(expected)), np.mean(np.diag(expected, 1))
    v, kappa = np.linalg.solve(coefficients, observed)
    var_full = float(np.sum(w * np.sum((v * own + kappa * adjacent) * w[None, :], axis=1)))
    return float(v), float(np.sum(full * full)) - var_full


def leave_one_out_cosine(minibatch_grads: np.ndarray, sizes: np.ndarray) -> float:
    """Mean over i of cos(g_i, G_-i), G_-i the gradient of the other minibatches, (B G_B - b_i g_i) /
    (B - b_i): a minibatch against data it is not part of, so pure noise gives about 0 (the cosine with
    G_B itself has a floor of about 1 / sqrt(n)). Needs n >= 2."""
    g, b = _checked(minibatch_grads, sizes)
    if g.shape[0] < 2:
        raise ValueError(f"the leave-one-out cosine needs at least 2 minibatches, got {g.shape[0]}")
    total = b.sum()
    summed = np.sum(b[:, None] * g, axis=0)
    others = (summed[None, :] - b[:, None] * g) / (total - b)[:, None]
    return float(np.mean(_cosine(g, others)))


def gradient_noise_stats(minibatch_grads: np.ndarray, sizes: np.ndarray, block_grads: np.ndarray | None = None,
                         block_sizes: np.ndarray | None = None) -> dict[str, float]:
    """The minibatch-level gradient diagnostics of one update (docs/metrics.md).

    Args:
        minibatch_grads: (n, P) flattened gradients g_i of the n minibatches of the first epoch.
        sizes: (n,) transitions in each minibatch; they partition the B = sizes.sum() used transitions.
        block_grads, block_sizes: the same gradient on contiguous blocks of those transitions in rollout
            order (same sizes), or None.

    Returns, with n >= 2: ``grad_noise_trace``, ``grad_noise_signal`` (the two estimates, the signal
    possibly <= 0), ``grad_noise_scale`` when the signal estimate is positive, and
    ``grad_cosine_leave_one_out``. With blocks (n >= 3): ``grad_noise_trace_blocks``,
    ``grad_noise_signal_blocks``, ``grad_noise_scale_blocks`` (positive signal), ``grad_design_effect``
    (trace of blocks / trace of random minibatches, when the latter is positive) and
    ``grad_cosine_successive_blocks`` (mean cosine of time-neighbouring blocks). Nothing with n = 1.
    """
    g, b = _checked(minibatch_grads, sizes)
    out: dict[str, float] = {}
    if g.shape[0] < 2:
        return out
    trace, signal = noise_components(g, b)
    out[M.GRAD_NOISE_TRACE], out[M.GRAD_NOISE_SIGNAL] = trace, signal
    if signal > 0:
        out[M.GRAD_NOISE_SCALE] = trace / signal
    out[M.GRAD_COSINE_LEAVE_ONE_OUT] = leave_one_out_cosine(g, b)
    if block_grads is not None and block_sizes is not None:
        blocks, bs = _checked(block_grads, block_sizes)
        if blocks.shape[0] >= 3:
            trace_b, signal_b = block_noise_components(blocks, bs)
            out[M.GRAD_NOISE_TRACE_BLOCKS], out[M.GRAD_NOISE_SIGNAL_BLOCKS] = trace_b, signal_b
            if signal_b > 0:
                out[M.GRAD_NOISE_SCALE_BLOCKS] = trace_b / signal_b
            if trace > 0:
                out[M.GRAD_DESIGN_EFFECT] = trace_b / trace
        if blocks.shape[0] >= 2:
            out[M.GRAD_COSINE_SUCCESSIVE_BLOCKS] = float(np.mean(_cosine(blocks[:-1], blocks[1:])))
    return out


# ------------------------------------------------------------------ per-transition gradients
def block_bounds(sizes: list[int] | np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of contiguous blocks of these sizes, in order."""
    stops = np.cumsum(np.asarray(sizes, dtype=np.int64)).tolist()
    return list(zip([0, *stops[:-1]], stops))


def transition_pairs(times: np.ndarray, seed: int, env_steps: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The pairs of per-transition gradients the lag cosines compare, as positions into ``times``.

    ``times`` (M,): the rollout positions of the update's used transitions, increasing. For lag k
    (``metrics.TRANSITION_LAGS``): every pair (t, t + k) of rollout positions that are both used (pairs
    may straddle an episode end, as the blocks do). ``grad_cosine_random_pairs``: M pairs of distinct used
    transitions drawn uniformly, from a generator of its own seeded by (seed, env_steps), so both learners
    draw the same pairs and no training stream moves. A lag without pairs is left out.
    """
    times = np.asarray(times, dtype=np.int64)
    m = len(times)
    position = np.full(int(times[-1]) + 1 if m else 0, -1, dtype=np.int64)
    position[times] = np.arange(m)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for k, name in zip(M.TRANSITION_LAGS, M.GRAD_COSINE_LAGS):
        later = times + k
        inside = later < len(position)
        first = np.flatnonzero(inside)
        second = position[later[inside]]
        keep = second >= 0
        if keep.any():
            out[name] = (first[keep], second[keep])
    if m >= 2:
        rng = np.random.default_rng([int(seed), int(env_steps), 20])
        first = rng.integers(m, size=m)
        second = (first + rng.integers(1, m, size=m)) % m  # uniform over the other m - 1
        out[M.GRAD_COSINE_RANDOM_PAIRS] = (first, second)
    return out


def transition_cosines(pairs: dict[str, tuple[np.ndarray, np.ndarray]], dots: Callable[[np.ndarray, np.ndarray], np.ndarray],
                       norms_sq: np.ndarray) -> dict[str, float]:
    """Mean cosine per entry of ``pairs`` (:func:`transition_pairs`), given ``dots(i, j)`` -> (len,) the
    dot products g_i . g_j of the per-transition gradients at positions i, j and their squared norms (M,);
    a pair with a zero gradient (advantage 0) counts as cosine 0."""
    out = {}
    for name, (i, j) in pairs.items():
        dot = np.asarray(dots(i, j), dtype=np.float64)
        norm = np.sqrt(norms_sq[i] * norms_sq[j])
        out[name] = float(np.mean(np.divide(dot, norm, out=np.zeros_like(dot), where=norm > 0)))
    return out


def factored_dots(factors: list[tuple[np.ndarray, np.ndarray]], extra: np.ndarray | None = None
                  ) -> tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], np.ndarray]:
    """(dots(i, j), squared norms (M,)) of per-transition gradients of an MLP given in factored form,
    without forming them (Goodfellow, "Efficient per-example gradient computations", 2015).

    ``factors``: per Linear layer (x (M, in), delta (M, out)), its input and the gradient of the summed
    loss with respect to its output, row t being transition t. Row t's gradient of that layer is x_t outer
    delta_t (weight) and delta_t (bias), so g_t . g_s = sum over layers of (x_t . x_s + 1)(delta_t .
    delta_s); ``extra`` (M, E): per-row gradients of parameters outside the layers (the continuous
    policy's log-std), added as they are. Computed in float64."""
    layers = [(np.asarray(x, dtype=np.float64), np.asarray(d, dtype=np.float64)) for x, d in factors]
    rest = None if extra is None else np.asarray(extra, dtype=np.float64)

    def rows_of(a: np.ndarray, index: np.ndarray) -> np.ndarray:
        # A run of consecutive positions (every lag of a vanilla update) is a view, not a gathered copy.
        if len(index) and int(index[-1]) - int(index[0]) == len(index) - 1:
            return a[int(index[0]):int(index[-1]) + 1]
        return a[index]

    def dots(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        total = np.zeros(len(i))
        for x, d in layers:
            total += (np.einsum("ij,ij->i", rows_of(x, i), rows_of(x, j)) + 1.0) * np.einsum(
                "ij,ij->i", rows_of(d, i), rows_of(d, j))
        if rest is not None:
            total += np.einsum("ij,ij->i", rows_of(rest, i), rows_of(rest, j))
        return total

    everyone = np.arange(len(layers[0][0]))
    return dots, dots(everyone, everyone)


def per_transition_cosines(grads: np.ndarray, times: np.ndarray, seed: int, env_steps: int) -> dict[str, float]:
    """:func:`transition_cosines` from the per-transition gradients themselves, (M, P) in rollout order
    (the tests' independent way; the learners use the factored form, :func:`factored_dots`)."""
    g = np.asarray(grads)
    chunk = 256  # rows at a time: a float64 copy of all (M, P) would be hundreds of MB for MuJoCo

    def dots(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        return np.concatenate([np.sum(g[i[s:s + chunk]].astype(np.float64) * g[j[s:s + chunk]], axis=1)
                               for s in range(0, len(i), chunk)] or [np.zeros(0)])

    everyone = np.arange(len(g))
    norms_sq = dots(everyone, everyone)
    return transition_cosines(transition_pairs(times, seed, env_steps), dots, norms_sq)


# ------------------------------------------------------------------ over updates
def pooled_noise_scale(traces: np.ndarray | list[float], signals: np.ndarray | list[float]) -> float:
    """Ratio-of-means noise scale over updates: mean(trace) / mean(signal), every update counted (those
    whose own signal estimate is <= 0 too); +inf when the mean signal is <= 0."""
    trace, signal = float(np.mean(traces)), float(np.mean(signals))
    return trace / signal if signal > 0 else math.inf


def median_noise_scale(traces: np.ndarray | list[float], signals: np.ndarray | list[float]) -> float:
    """Median over updates of trace / signal, an update with signal <= 0 counted as +inf (an undefined
    estimate is a noise scale too large to measure, not a missing one)."""
    t, s = np.asarray(traces, dtype=np.float64), np.asarray(signals, dtype=np.float64)
    ratios = np.divide(t, s, out=np.full(t.shape, np.inf), where=s > 0)
    return float(np.median(ratios))
