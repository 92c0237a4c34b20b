"""The ``resampled`` control: Method 3's minibatches (floor(p T) transitions per epoch, minibatches of
``minibatch_size``), drawn afresh from all T transitions every epoch.

- With one epoch (the discrete presets) it is Method 3 in distribution; it even makes Method 3's draws
  (the same generator calls), so rows agree exactly, seed by seed, in both learners.
- With several epochs it takes Method 3's steps at Method 3's minibatch size, but the epochs together see
  more of the rollout: the expected count of distinct transitions is T (1 - (1 - p)^E) (each epoch draws
  a uniform floor(p T)-subset independently), where Method 3 sees floor(p T).
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import TimeLimit

from trainables.ppo import metrics as M
from trainables.ppo.batched import SeedBatchTrainer
from trainables.ppo.config import ConfigError, PPOConfig, epoch_order, kept_count, update_indices
from trainables.ppo.lockstep import GymEnvs, cartpole_lockstep_applies, member_envs, mujoco_lockstep_applies
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import PPOTrainer


def without_sps(rows: list[dict[str, float]]) -> list[dict[str, float]]:
    return [{k: v for k, v in row.items() if k != M.SPS} for row in rows]


def test_with_one_epoch_resampled_is_method_3_seed_by_seed() -> None:
    base = paper_preset("CartPole-v1", 0.75) | dict(total_steps=3 * 1400, eval_episodes=2)
    assert base["update_epochs"] == 1
    rows = {}
    for method in ("subsample", "resampled"):
        trainer = SeedBatchTrainer.from_seeds(PPOConfig(**base | dict(method=method)), [0, 1, 2])
        rows[method] = [trainer.train_iteration() for _ in range(3)]
        trainer.close()
    for a, b in zip(rows["subsample"], rows["resampled"], strict=True):
        assert without_sps(a) == without_sps(b)
        assert all(row[M.KEPT_TRANSITIONS] == kept_count(0.75, 1400) for row in a)
    single = PPOTrainer(PPOConfig(**base | dict(method="resampled", seed=1, total_steps=1400)))
    assert without_sps([single.train_iteration()])[0] == pytest.approx(without_sps([rows["resampled"][0][1]])[0],
                                                                        rel=1e-4, abs=1e-6)
    single.close()


def test_every_epoch_draws_a_fresh_subset_of_the_same_size() -> None:
    config = PPOConfig(method="resampled", subsample_fraction=0.5, rollout_steps=1400, update_epochs=4)
    subsample = dataclasses.replace(config, method="subsample")
    rng = np.random.default_rng(0)
    indices = update_indices(config, 1400, rng)
    assert len(indices) == 1400  # nothing is dropped for the whole update
    epochs = [epoch_order(config, indices, rng) for _ in range(4)]
    assert all(len(e) == 700 and len(set(e.tolist())) == 700 for e in epochs)
    assert len(set(epochs[0].tolist()) & set(epochs[1].tolist())) < 500  # ~350 shared by chance
    assert config.minibatches_per_epoch == subsample.minibatches_per_epoch == math.ceil(700 / 96)
    # Distinct transitions over the epochs: T (1 - (1 - p)^E) = 1312.5 in expectation; with 200 updates
    # the mean is within a few of it (the count's sd per update is ~9).
    counts = []
    for _ in range(200):
        seen = set()
        for _ in range(4):
            seen.update(epoch_order(config, indices, rng).tolist())
        counts.append(len(seen))
    assert np.mean(counts) == pytest.approx(1400 * (1 - 0.5 ** 4), abs=3.0)


def test_a_multi_epoch_update_trains_on_more_transitions_in_the_same_steps() -> None:
    params = paper_preset("Hopper-v5", 0.75) | dict(rollout_steps=512, minibatch_size=64, total_steps=1024)
    assert params["update_epochs"] == 8
    steps, kept = {}, {}
    for method in ("subsample", "resampled"):
        trainer = PPOTrainer(PPOConfig(**params | dict(method=method, seed=3)))
        rollout, _ = trainer.collect_rollout()
        batch, _ = trainer.prepare_batch(rollout)
        result = trainer.update(batch, trainer.update_indices(len(rollout.rewards)))
        steps[method], kept[method] = len(result.steps), result.metrics[M.KEPT_TRANSITIONS]
        trainer.close()
    assert steps["subsample"] == steps["resampled"] == 8 * math.ceil(384 / 64)
    assert kept["subsample"] == 384
    assert kept["resampled"] > 500  # 512 (1 - 0.25^8) = 511.99 expected


def test_resampled_needs_a_fraction_that_fills_a_minibatch() -> None:
    with pytest.raises(ConfigError, match=r"floor\(subsample_fraction \* rollout_steps\) = floor\(0.05 \* 1400\) = 70 "
                                          r"is smaller than minibatch_size=96"):
        PPOConfig(method="resampled", subsample_fraction=0.05)


# ---------------------------------------------------------------------------------------- time limits
def test_lockstep_refuses_an_env_with_a_second_time_limit() -> None:
    assert not cartpole_lockstep_applies(TimeLimit(gym.make("CartPole-v1"), 800))
    assert not mujoco_lockstep_applies(TimeLimit(gym.make("Hopper-v5"), 2000))
    assert isinstance(member_envs([TimeLimit(gym.make("CartPole-v1"), 800) for _ in range(3)], True), GymEnvs)


@pytest.mark.parametrize("inner, outer", [(10, 800), (800, 10)])
def test_a_wrapped_env_truncates_at_its_smallest_limit(inner: int, outer: int) -> None:
    # Random CartPole episodes last more than 10 steps (the pole needs ~9 steps at least to fall past 12
    # degrees from rest), so every episode ends by the 10-step limit, whichever wrapper holds it.
    def factory(env_id: str) -> gym.Env:
        return TimeLimit(gym.make(env_id, max_episode_steps=inner), outer)

    config = PPOConfig(rollout_steps=450, minibatch_size=64, d_model=32)
    trainer = SeedBatchTrainer.from_seeds(config, [0, 1, 2], factory)
    assert isinstance(trainer._envs, GymEnvs)
    rollouts, _ = trainer.collect_rollout()
    for slot in range(3):
        ends = np.flatnonzero(rollouts.episode_end[slot])
        lengths = np.diff(np.concatenate([[-1], ends]))
        assert lengths.max() <= 10 and (lengths == 10).mean() > 0.5
        assert rollouts.episode_end[slot].sum() > rollouts.terminated[slot].sum()  # truncations happened
    trainer.close()
