"""Metric names: the one definition the learners, MLflow logging, the analysis and the tests share.

docs/metrics.md says what each metric means and when a row holds it (absent: not measured in that
update; a present non-finite value: training diverged, recorded as a :class:`Divergence`).
"""

from __future__ import annotations

from dataclasses import dataclass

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
GRAD_COSINE_SUCCESSIVE = "grad_cosine_successive"
GRAD_COSINE_BATCH = "grad_cosine_batch"

METRIC_NAMES: tuple[str, ...] = (
    ENV_STEPS, EVAL_RETURN, TRAIN_RETURN, KL, ENTROPY, EXPLAINED_VARIANCE, VALUE_BIAS,
    CRITIC_LOSS, POLICY_LOSS, CLIP_FRACTION, KEPT_TRANSITIONS, SPS, KL_AFTER, ENTROPY_SQUASHED,
    RETURN_MEAN, GRAD_NOISE_SCALE, GRAD_COSINE_SUCCESSIVE, GRAD_COSINE_BATCH,
)
"""Every metric a row may hold, in docs/metrics.md's order."""

GRADIENT_DIAGNOSTICS: tuple[str, ...] = (GRAD_NOISE_SCALE, GRAD_COSINE_SUCCESSIVE, GRAD_COSINE_BATCH)
"""Present only with ``gradient_diagnostics`` on."""

SOMETIMES_ABSENT: tuple[str, ...] = (EVAL_RETURN, TRAIN_RETURN, EXPLAINED_VARIANCE, *GRADIENT_DIAGNOSTICS)
"""Metrics a row holds only when they were measured in that update (docs/metrics.md)."""

ALWAYS_PRESENT: tuple[str, ...] = tuple(m for m in METRIC_NAMES if m not in SOMETIMES_ABSENT)
"""Metrics every row holds."""

STABILITY_METRICS: tuple[str, ...] = (
    KL, ENTROPY, EXPLAINED_VARIANCE, VALUE_BIAS, CRITIC_LOSS, EVAL_RETURN,
)
"""The paper's six stability metrics."""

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
