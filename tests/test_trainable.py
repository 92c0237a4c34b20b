"""The Tune trainable: config resolution, metrics with env_steps, checkpoints through Tune's API."""

from pathlib import Path

import pytest

from trainables.ppo.config import ConfigError
from trainables.ppo.metrics import METRIC_NAMES
from trainables.tune_trainable import HISTORY, PPOTrainable, resolve_config


def test_resolve_applies_preset_then_companions_then_params() -> None:
    config = resolve_config({"env_id": "Hopper-v5", "subsample_fraction": 0.75, "seed": 3,
                             "companions": {"0.75": {"update_epochs": 4, "d_model": 64}, "1": {"d_model": 32}},
                             "clip_coef": 0.1})
    assert (config.method, config.update_epochs, config.d_model, config.clip_coef, config.seed) == (
        "subsample", 4, 64, 0.1, 3)
    assert config.actor_lr == 9e-5  # from the paper preset


def test_unknown_key_names_the_closest() -> None:
    with pytest.raises(ConfigError, match="unknown config key 'update_epoch'; did you mean 'update_epochs'"):
        resolve_config({"env_id": "CartPole-v1", "update_epoch": 2})
    with pytest.raises(ValueError, match="preset='paper' has no settings for env 'MountainCar-v0'"):
        resolve_config({"env_id": "MountainCar-v0"})


def test_trainable_reports_metrics_and_round_trips_a_checkpoint(tmp_path: Path) -> None:
    params = {"env_id": "CartPole-v1", "method": "subsample", "subsample_fraction": 0.75, "total_steps": 5600,
              "seed": 1, "eval_interval": 1400}
    first = PPOTrainable(config=params, storage=None)
    result = first.train()
    assert set(METRIC_NAMES) <= set(result) and result["env_steps"] == 1400
    assert len(result[HISTORY]) == 1 and not result["done"]
    checkpoint = first.save(str(tmp_path / "ckpt"))
    expected = first.train()
    second = PPOTrainable(config=params, storage=None)
    second.restore(checkpoint)
    restored = second.train()
    for key in METRIC_NAMES:
        if key != "sps":
            assert restored[key] == expected[key], key
    first.stop()
    second.stop()
