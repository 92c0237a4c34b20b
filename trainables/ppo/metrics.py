"""Metric names: the one definition the trainable, MLflow logging, the analysis and the tests share.

See DESIGN.md, "Contracts other parts rely on", for what each metric means.
"""

from __future__ import annotations

ENV_STEPS = "env_steps"
EVAL_RETURN = "eval_return"
TRAIN_RETURN = "train_return"
KL = "kl"
ENTROPY = "entropy"
EXPLAINED_VARIANCE = "explained_variance"
VALUE_BIAS = "value_bias"
CRITIC_LOSS = "critic_loss"
POLICY_LOSS = "policy_loss"
CLIP_FRACTION = "clip_fraction"
KEPT_TRANSITIONS = "kept_transitions"
SPS = "sps"

METRIC_NAMES: tuple[str, ...] = (
    ENV_STEPS, EVAL_RETURN, TRAIN_RETURN, KL, ENTROPY, EXPLAINED_VARIANCE, VALUE_BIAS,
    CRITIC_LOSS, POLICY_LOSS, CLIP_FRACTION, KEPT_TRANSITIONS, SPS,
)
"""Every metric reported per update, in DESIGN.md's order."""

STABILITY_METRICS: tuple[str, ...] = (
    KL, ENTROPY, EXPLAINED_VARIANCE, VALUE_BIAS, CRITIC_LOSS, EVAL_RETURN,
)
"""The paper's six stability metrics."""
