"""Checkpoint round trip: a trainer restored from a saved state continues exactly as the original."""

import io
import math

import pytest
import torch

from trainables.ppo.config import PPOConfig
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import PPOTrainer


def roundtrip(state: dict) -> dict:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=False)


def continue_both(config: PPOConfig, before: int, after: int) -> tuple[list, list]:
    original = PPOTrainer(config)
    for _ in range(before):
        original.train_iteration()
    saved = roundtrip(original.state_dict())
    restored = PPOTrainer.from_state(saved)
    a = [original.train_iteration() for _ in range(after)]
    b = [restored.train_iteration() for _ in range(after)]
    original.close()
    restored.close()
    return a, b


def assert_same(a: list, b: list) -> None:
    for x, y in zip(a, b, strict=True):
        assert list(x) == list(y)  # the same metrics measured
        for key in x:
            if key != "sps":
                assert x[key] == y[key] or (math.isnan(x[key]) and math.isnan(y[key])), key


def test_restored_trainer_continues_identically_mid_episode() -> None:
    # 1400-step rollouts end mid-episode on CartPole once it balances; the episode is replayed.
    config = PPOConfig(method="subsample", subsample_fraction=0.75, total_steps=20_000, eval_interval=2800, seed=2)
    a, b = continue_both(config, before=3, after=3)
    assert_same(a, b)


def test_restored_trainer_continues_identically_steps_matched_with_diagnostics() -> None:
    config = PPOConfig(method="steps_matched", subsample_fraction=0.6, total_steps=14_000, eval_interval=2800,
                       gradient_diagnostics=True, seed=4)
    a, b = continue_both(config, before=2, after=3)
    assert_same(a, b)
    assert all("grad_noise_trace" in row and "grad_cosine_lag1" in row for row in a)


def test_restored_trainer_continues_identically_continuous_with_normalisation() -> None:
    params = paper_preset("Hopper-v5") | {"rollout_steps": 256, "minibatch_size": 64, "total_steps": 4096,
                                         "normalize_observations": True, "normalize_rewards": True,
                                         "eval_episodes": 1, "eval_interval": 512}
    a, b = continue_both(PPOConfig(**params), before=2, after=2)
    assert_same(a, b)


def test_restoring_into_a_different_config_is_refused() -> None:
    trainer = PPOTrainer(PPOConfig(seed=1, total_steps=2800))
    state = trainer.state_dict()
    other = PPOTrainer(PPOConfig(seed=2, total_steps=2800))
    with pytest.raises(ValueError, match=r"different config \(saved, current\): \{'seed': \(1, 2\)\}"):
        other.load_state_dict(state)
