"""Gradient-noise diagnostics of one update: the noise scale B_simple and minibatch-gradient cosines.

Pure numpy, shared by every learner. The learner computes, at the pre-update parameters, the actor's
policy-loss gradient on each minibatch of the update's first epoch (a partition of the kept transitions);
this module turns them into the metrics of docs/metrics.md. The gradient on all kept transitions
together, G_B, follows from them (:func:`full_gradient`), so no learner needs another backward pass and
both compute it the same way.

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
B_simple an underestimate when that correlation is strong. A single update's estimate is noisy (n is
small); compare medians over updates.
"""

from __future__ import annotations

import numpy as np

# No BLAS call here (no ``@``, ``np.dot``): OpenBLAS threads a dot or gemv of this size and its idle
# threads then spin, taking a second core from a learner meant to hold one (measured: +55 ms of CPU per
# CartPole update on another thread). Elementwise products and reductions stay on the calling thread.

from trainables.ppo.metrics import GRAD_COSINE_BATCH, GRAD_COSINE_SUCCESSIVE, GRAD_NOISE_SCALE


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


def gradient_noise_stats(minibatch_grads: np.ndarray, sizes: np.ndarray) -> dict[str, float]:
    """The gradient diagnostics of one update (docs/metrics.md).

    Args:
        minibatch_grads: (n, P) flattened gradients g_i of the n minibatches, in the epoch's order.
        sizes: (n,) transitions in each minibatch; they partition the B = sizes.sum() kept transitions,
            whose gradient G_B is :func:`full_gradient` of both.

    Returns ``grad_cosine_batch`` always, ``grad_cosine_successive`` when n >= 2, and
    ``grad_noise_scale`` when n >= 2 and the |G|^2 estimate is positive (with few minibatches and a
    small signal it can come out <= 0, and a ratio with it means nothing).
    """
    g, b = _checked(minibatch_grads, sizes)
    out = {GRAD_COSINE_BATCH: float(np.mean(_cosine(g, full_gradient(g, b))))}
    if g.shape[0] < 2:
        return out
    out[GRAD_COSINE_SUCCESSIVE] = float(np.mean(_cosine(g[:-1], g[1:])))
    trace_sigma, signal = noise_components(g, b)
    if signal > 0:
        out[GRAD_NOISE_SCALE] = trace_sigma / signal
    return out
