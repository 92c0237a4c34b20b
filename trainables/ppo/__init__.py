"""The PPO core: rollout -> GAE -> subsample -> update. Knows torch and gymnasium, not Ray or MLflow."""

from trainables.ppo.config import METHODS, ConfigError, PPOConfig, config_keys, make_config
from trainables.ppo.metrics import METRIC_NAMES, STABILITY_METRICS
from trainables.ppo.presets import PAPER_ENVS, paper_preset, tuned_preset


def __getattr__(name: str):
    """``PPOTrainer`` on first use: the config, presets and metric names need no torch, and every command
    that only reads a study file (a dry run's checks, an error, the analysis) starts seconds sooner."""
    if name == "PPOTrainer":
        from trainables.ppo.trainer import PPOTrainer

        return PPOTrainer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "METHODS", "METRIC_NAMES", "PAPER_ENVS", "STABILITY_METRICS", "ConfigError", "PPOConfig",
    "PPOTrainer", "config_keys", "make_config", "paper_preset", "tuned_preset",
]
