"""Rollout collection: one environment running on across episode and rollout boundaries."""

import gymnasium as gym
import numpy as np

from trainables.ppo.config import PPOConfig
from trainables.ppo.trainer import PPOTrainer


def short_cartpole(env_id: str) -> gym.Env:
    return gym.make(env_id, max_episode_steps=7)  # every episode ends by truncation after 7 steps or earlier


class Recorder(gym.Wrapper):
    """Records what the environment returned: every step's observation and end flags, every reset's
    observation (a plain pass-through; the environment itself is the real one)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.steps: list[tuple[np.ndarray, bool, bool]] = []
        self.resets: list[np.ndarray] = []

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps.append((np.array(obs), bool(terminated), bool(truncated)))
        return obs, reward, terminated, truncated, info

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.resets.append(np.array(obs))
        return obs, info


def test_truncated_steps_keep_the_final_observation_by_value() -> None:
    recorders: list[Recorder] = []

    def factory(env_id: str) -> gym.Env:
        recorders.append(Recorder(short_cartpole(env_id)))
        return recorders[-1]

    trainer = PPOTrainer(PPOConfig(rollout_steps=100, minibatch_size=10, seed=3), env_factory=factory)
    train_env = recorders[0]  # the first env built is the training env
    rollout, _ = trainer.collect_rollout()
    returned = np.stack([obs for obs, _, _ in train_env.steps])
    truncated = np.array([t for _, _, t in train_env.steps])
    terminated = np.array([t for _, t, _ in train_env.steps])
    assert len(train_env.steps) == 100 and truncated.sum() >= 3
    np.testing.assert_array_equal(rollout.terminated, terminated)
    np.testing.assert_array_equal(rollout.episode_end, terminated | truncated)
    # Every next_obs is the observation the env returned for that step: at an episode end the final
    # observation, not the reset observation the next transition starts from.
    np.testing.assert_array_equal(rollout.next_obs, returned.astype(np.float32))
    resets = np.stack(train_env.resets[1:])  # the resets after each episode end, in order
    ends = np.flatnonzero(rollout.episode_end)
    np.testing.assert_array_equal(rollout.obs[ends[ends < 99] + 1], resets[:len(ends[ends < 99])])
    assert not np.allclose(rollout.next_obs[ends], resets[:len(ends)])
    trainer.close()


def test_episodes_run_across_rollouts() -> None:
    trainer = PPOTrainer(PPOConfig(rollout_steps=100, minibatch_size=10, seed=3), env_factory=short_cartpole)
    first, finished = trainer.collect_rollout()
    ends = np.flatnonzero(first.episode_end)
    assert len(finished) == len(ends) and len(ends) >= 100 // 7
    for t in range(99):
        if not first.episode_end[t]:
            np.testing.assert_array_equal(first.next_obs[t], first.obs[t + 1])
    # The case under test: the first rollout ends inside an episode (7-step episodes end at steps 6, 13,
    # ..., 97 of it, so steps 98 and 99 begin the next one).
    assert not first.episode_end[-1] and ends[-1] < 99
    second, finished_second = trainer.collect_rollout()
    # The last transition bootstraps from the observation the next rollout starts from: no reset between.
    np.testing.assert_array_equal(first.next_obs[-1], second.obs[0])
    # The episode the second rollout finishes first began in the first one: its return (CartPole pays 1 a
    # step) counts the steps of both rollouts.
    first_end = int(np.flatnonzero(second.episode_end)[0])
    assert finished_second[0] == (99 - ends[-1]) + (first_end + 1) > first_end + 1
    assert trainer.env_steps == 200
    trainer.close()


def test_time_limit_episodes_are_truncated_not_terminated() -> None:
    # HalfCheetah never terminates; its 1000-step episodes only truncate.
    trainer = PPOTrainer(PPOConfig(env_id="HalfCheetah-v5", rollout_steps=1000, minibatch_size=100))
    rollout, finished = trainer.collect_rollout()
    assert rollout.episode_end[-1] and not rollout.terminated.any() and len(finished) == 1
    trainer.close()
