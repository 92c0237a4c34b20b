"""The PPO core: rollout -> GAE -> subsample -> update. Knows torch and gymnasium, not Ray or MLflow."""

from trainables.ppo.config import METHODS, ConfigError, PPOConfig, config_keys, make_config
from trainables.ppo.metrics import METRIC_NAMES, STABILITY_METRICS
from trainables.ppo.presets import PAPER_ENVS, paper_preset, tuned_preset
from trainables.ppo.trainer import PPOTrainer

__all__ = [
    "METHODS", "METRIC_NAMES", "PAPER_ENVS", "STABILITY_METRICS", "ConfigError", "PPOConfig",
    "PPOTrainer", "config_keys", "make_config", "paper_preset", "tuned_preset",
]
