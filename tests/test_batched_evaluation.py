"""The seed-batched learner's evaluation runs every episode of every member at once (episode k of member s
on its own env, lockstep where the env allows it) and gives the numbers of the members' episodes run one
after another on one plain gymnasium env each, as the learner evaluated before: the same seeds, the same
per-member forward, bit-identical means."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from trainables.ppo.batched import SeedBatchTrainer
from trainables.ppo.config import PPOConfig
from trainables.ppo.lockstep import AcrobotLockstep, CartPoleLockstep, GymEnvs, MujocoLockstep
from trainables.ppo.trainer import EVAL_SEED_OFFSET


def sequential_evaluation(trainer: SeedBatchTrainer, slots: list[int]) -> dict[int, float]:
    """The evaluation as the learner did it before: member by member, episode after episode, on one
    gym.make env per member, with the batched policy's one-row-per-member forward."""
    c = trainer.config
    policy = trainer._policy()
    members = trainer._live_members()
    result = {}
    for i in slots:
        env = gym.make(c.env_id)
        returns = []
        for k in range(c.eval_episodes):
            raw, _ = env.reset(seed=EVAL_SEED_OFFSET + 1000 * members[i].config.seed + k)
            total, done = 0.0, False
            while not done:
                obs = np.zeros((len(members), trainer.obs_dim), dtype=np.float32)
                row = members[i].normalize_obs(raw, update=False) if c.normalize_observations else raw
                obs[i] = row
                out = policy.forward(obs)
                action = policy.to_env(out)[i] if trainer.continuous else int(out[i].argmax())
                raw, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
        env.close()
        result[i] = float(np.mean(returns))
    return result


@pytest.mark.parametrize("env_id, layer, extra", [
    ("CartPole-v1", CartPoleLockstep, {}),
    ("Acrobot-v1", AcrobotLockstep, {"normalize_observations": True}),
    ("Pendulum-v1", GymEnvs, {}),
    ("Hopper-v5", MujocoLockstep, {}),
])
def test_evaluation_of_all_episodes_at_once_equals_episodes_one_after_another(env_id: str, layer: type,
                                                                               extra: dict) -> None:
    config = PPOConfig(env_id=env_id, rollout_steps=256, minibatch_size=64, d_model=32, eval_episodes=3,
                       total_steps=100_000, **extra)
    trainer = SeedBatchTrainer([dataclasses.replace(config, seed=s) for s in (4, 9, 2)])
    assert isinstance(trainer._eval_envs, layer) and len(trainer._eval_envs) == 9
    trainer.train_iteration()  # a policy that is not the initial one (and, normalised, moved statistics)
    for slots in ([0, 1, 2], [2, 0]):
        ours = trainer.evaluate(slots)
        assert ours == sequential_evaluation(trainer, slots)
        assert list(ours) == slots
    # the members' numbers differ (a stuck stack would give one number); an untrained Acrobot policy
    # truncates every episode at -500 (its dynamics are checked bit for bit in test_batched_envs.py)
    if env_id != "Acrobot-v1":
        assert len(set(trainer.evaluate().values())) > 1
    trainer.close()


def test_evaluation_after_a_member_stopped_uses_the_remaining_members_envs() -> None:
    config = PPOConfig(env_id="CartPole-v1", rollout_steps=256, minibatch_size=64, d_model=32, eval_episodes=2)
    trainer = SeedBatchTrainer([dataclasses.replace(config, seed=s) for s in (1, 2, 3)])
    trainer.train_iteration()
    trainer._stop([1])  # as a diverged member is taken out
    assert len(trainer._eval_envs) == 4 and [m.config.seed for m in trainer._live_members()] == [1, 3]
    assert trainer.evaluate() == sequential_evaluation(trainer, [0, 1])
    trainer.close()
