"""Rollout collection: one environment running on across episode and rollout boundaries."""

import gymnasium as gym
import numpy as np

from trainables.ppo.config import PPOConfig
from trainables.ppo.trainer import PPOTrainer


def short_cartpole(env_id: str) -> gym.Env:
    return gym.make(env_id, max_episode_steps=7)  # every episode ends by truncation after 7 steps or earlier


def test_truncation_keeps_final_observation_and_episodes_run_across_rollouts() -> None:
    trainer = PPOTrainer(PPOConfig(rollout_steps=100, minibatch_size=10, seed=3), env_factory=short_cartpole)
    first, finished = trainer.collect_rollout()
    ends = np.flatnonzero(first.episode_end)
    assert len(finished) == len(ends) and len(ends) >= 100 // 7
    truncations = first.episode_end & ~first.terminated
    assert truncations.any()
    for t in range(99):
        if first.episode_end[t]:
            # next_obs is the episode's final observation, not the reset observation that follows.
            assert not np.allclose(first.next_obs[t], first.obs[t + 1])
        else:
            np.testing.assert_array_equal(first.next_obs[t], first.obs[t + 1])
    # The last transition bootstraps from the observation the next rollout starts from.
    second, _ = trainer.collect_rollout()
    if not first.episode_end[-1]:
        np.testing.assert_array_equal(first.next_obs[-1], second.obs[0])
    assert trainer.env_steps == 200
    trainer.close()


def test_time_limit_episodes_are_truncated_not_terminated() -> None:
    # HalfCheetah never terminates; its 1000-step episodes only truncate.
    trainer = PPOTrainer(PPOConfig(env_id="HalfCheetah-v5", rollout_steps=1000, minibatch_size=100))
    rollout, finished = trainer.collect_rollout()
    assert rollout.episode_end[-1] and not rollout.terminated.any() and len(finished) == 1
    trainer.close()
