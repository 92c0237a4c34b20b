"""Metric names: the one definition the learners, MLflow logging, the analysis and the tests share.

docs/metrics.md says what each metric means and when a row holds it (absent: not measured in that
update; a present non-finite value: training diverged, recorded as a :class:`Divergence`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ENV_STEPS = "env_steps"
EVAL_RETURN = "eval_return"
TRAIN_RETURN = "train_return"
KL = "kl"
KL_AFTER = "kl_after"
ENTROPY = "entropy"
ENTROPY_SQUASHED = "entropy_squashed"
EXPLAINED_VARIANCE = "explained_variance"
VALUE_BIAS = "value_bias"
RETURN_MEAN = "return_mean"
CRITIC_LOSS = "critic_loss"
POLICY_LOSS = "policy_loss"
CLIP_FRACTION = "clip_fraction"
KEPT_TRANSITIONS = "kept_transitions"
SPS = "sps"
GRAD_NOISE_SCALE = "grad_noise_scale"
GRAD_NOISE_TRACE = "grad_noise_trace"
GRAD_NOISE_SIGNAL = "grad_noise_signal"
GRAD_NOISE_SCALE_BLOCKS = "grad_noise_scale_blocks"
GRAD_NOISE_TRACE_BLOCKS = "grad_noise_trace_blocks"
GRAD_NOISE_SIGNAL_BLOCKS = "grad_noise_signal_blocks"
GRAD_DESIGN_EFFECT = "grad_design_effect"
GRAD_COSINE_LEAVE_ONE_OUT = "grad_cosine_leave_one_out"
GRAD_COSINE_SUCCESSIVE_BLOCKS = "grad_cosine_successive_blocks"
TRANSITION_LAGS: tuple[int, ...] = (1, 2, 4, 8, 16, 64)
"""The lags k (in rollout steps) of the per-transition gradient cosines ``grad_cosine_lag<k>``."""
GRAD_COSINE_LAGS: tuple[str, ...] = tuple(f"grad_cosine_lag{k}" for k in TRANSITION_LAGS)
GRAD_COSINE_RANDOM_PAIRS = "grad_cosine_random_pairs"

METRIC_NAMES: tuple[str, ...] = (
    ENV_STEPS, EVAL_RETURN, TRAIN_RETURN, KL, ENTROPY, EXPLAINED_VARIANCE, VALUE_BIAS,
    CRITIC_LOSS, POLICY_LOSS, CLIP_FRACTION, KEPT_TRANSITIONS, SPS, KL_AFTER, ENTROPY_SQUASHED,
    RETURN_MEAN, GRAD_NOISE_SCALE, GRAD_NOISE_TRACE, GRAD_NOISE_SIGNAL, GRAD_NOISE_SCALE_BLOCKS,
    GRAD_NOISE_TRACE_BLOCKS, GRAD_NOISE_SIGNAL_BLOCKS, GRAD_DESIGN_EFFECT, GRAD_COSINE_LEAVE_ONE_OUT,
    GRAD_COSINE_SUCCESSIVE_BLOCKS, *GRAD_COSINE_LAGS, GRAD_COSINE_RANDOM_PAIRS,
)
"""Every metric a row may hold, in docs/metrics.md's order."""

GRADIENT_DIAGNOSTICS: tuple[str, ...] = METRIC_NAMES[METRIC_NAMES.index(GRAD_NOISE_SCALE):]
"""Present only with ``gradient_diagnostics`` on (each only when defined in that update, docs/metrics.md)."""

SOMETIMES_ABSENT: tuple[str, ...] = (EVAL_RETURN, TRAIN_RETURN, EXPLAINED_VARIANCE, *GRADIENT_DIAGNOSTICS)
"""Metrics a row holds only when they were measured in that update (docs/metrics.md)."""

ALWAYS_PRESENT: tuple[str, ...] = tuple(m for m in METRIC_NAMES if m not in SOMETIMES_ABSENT)
"""Metrics every row holds."""

STABILITY_METRICS: tuple[str, ...] = (
    KL, ENTROPY, EXPLAINED_VARIANCE, VALUE_BIAS, CRITIC_LOSS, EVAL_RETURN,
)
"""The paper's six stability metrics."""

ACTOR_GRAD_NORM = "actor_grad_norm"
CRITIC_GRAD_NORM = "critic_grad_norm"
STEP_QUANTITIES: tuple[str, ...] = (POLICY_LOSS, ACTOR_GRAD_NORM, CRITIC_LOSS, CRITIC_GRAD_NORM)
"""What a learner checks for divergence at every optimizer step, in the order a step computes them: the
minibatch's policy loss, the actor's total gradient norm before clipping, the minibatch's critic loss,
the critic's total gradient norm before clipping. These are one step's values: a :class:`Divergence`
that names ``policy_loss`` or ``critic_loss`` with a step's value holds that minibatch's loss (the row's
metric of that name, the mean over steps, is then non-finite too); the gradient norms are no row metrics.

The divergence check's fixed order: the optimizer steps in the order they ran, each in this order, then
the row's metrics in ``METRIC_NAMES`` order (``eval_return`` last of all: it is measured only when
nothing before it was non-finite)."""

EV_MIN_RELATIVE_STD = 0.01
"""``explained_variance`` is left out of a row when std(R) < this x mean(abs(R)) over the rollout's
lambda-returns R: Var(R) is then round-off-sized and the ratio meaningless (docs/metrics.md)."""


@dataclass(frozen=True)
class Divergence:
    """Where a learner first met a non-finite value; it stops there (``done`` is true)."""

    update: int
    """1-based number of the update whose row or gradients held the value."""
    env_steps: int
    """Env steps collected when it happened."""
    metric: str
    """The quantity: a metric name, or ``actor_grad_norm`` / ``critic_grad_norm``."""
    value: float
    """The non-finite value itself (nan, inf or -inf)."""


def rollout_metrics(returns: np.ndarray, values: np.ndarray) -> dict[str, float]:
    """The pre-update metrics of a rollout from its lambda-returns R (N,) and critic values V (N,).

    ``value_bias`` = mean(R - V) (positive: the critic underestimates), ``return_mean`` = mean(R), and
    ``explained_variance`` = 1 - Var(R - V) / Var(R) unless R is degenerate: std(R) <
    EV_MIN_RELATIVE_STD x mean(abs(R)), or Var(R) = 0 (then the ratio is undefined even when
    mean(abs(R)) = 0 too).
    """
    returns = np.asarray(returns, dtype=np.float64)
    residual = returns - np.asarray(values, dtype=np.float64)
    out = {VALUE_BIAS: float(residual.mean()), RETURN_MEAN: float(returns.mean())}
    var_returns = float(np.var(returns))
    if var_returns > 0 and math.sqrt(var_returns) >= EV_MIN_RELATIVE_STD * float(np.mean(np.abs(returns))):
        out[EXPLAINED_VARIANCE] = 1.0 - float(np.var(residual)) / var_returns
    return out


def ordered_row(measured: dict[str, float]) -> dict[str, float]:
    """The row of an update: the metrics in ``measured`` in ``METRIC_NAMES`` order; a key that is no
    metric name is a ValueError (a misspelt metric must not vanish from the row)."""
    unknown = sorted(set(measured) - set(METRIC_NAMES))
    if unknown:
        raise ValueError(f"not metric names: {', '.join(unknown)}; the names are {', '.join(METRIC_NAMES)}")
    return {name: measured[name] for name in METRIC_NAMES if name in measured}
