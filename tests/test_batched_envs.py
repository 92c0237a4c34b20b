"""The seed-batched learner's acting and environments: the lockstep CartPole is bit-identical to
``gym.make("CartPole-v1")``, the lockstep Acrobot, Hopper and HalfCheetah to theirs, the batched policy samples exactly what ``NumpyActor`` samples, and a member's
rollout is what a plain gymnasium env gives for its episode seeds and actions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import gymnasium as gym
from gymnasium.wrappers import TransformReward

from trainables.ppo.batched import SeedBatchTrainer, _Policy
from trainables.ppo.config import PPOConfig
from gymnasium.envs.classic_control.acrobot import AcrobotEnv

from trainables.ppo.lockstep import (AcrobotLockstep, CartPoleLockstep, GymEnvs, MujocoLockstep,
                                     acrobot_lockstep_applies, cartpole_lockstep_applies, member_envs,
                                     mujoco_lockstep_applies)
from trainables.ppo.networks import DiscreteActor, NumpyActor, TanhGaussianActor
from trainables.ppo.stacked import Layout


def test_lockstep_cartpole_is_bit_identical_to_the_gym_env() -> None:
    S = 4
    reference = [gym.make("CartPole-v1") for _ in range(S)]
    lockstep = CartPoleLockstep([gym.make("CartPole-v1") for _ in range(S)])
    rng = np.random.default_rng(0)
    state = []
    for i, env in enumerate(reference):
        seed = int(rng.integers(2**31 - 1))
        obs, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(lockstep.reset(i, seed), obs)
        state.append(obs)
    out = np.zeros((S, 4))
    episodes = truncations = 0
    for t in range(6000):
        obs = np.array(state)
        # a balancing controller (long episodes, time-limit truncations) mixed with random pushes
        actions = (obs[:, 2] + 0.5 * obs[:, 3] + rng.normal(0, 0.02, S) > 0).astype(np.int64)
        if t % 4 == 0:
            actions = rng.integers(2, size=S)
        rewards, terminated, truncated = lockstep.step(actions, out)
        for i, env in enumerate(reference):
            obs_i, reward, term, trunc, _ = env.step(int(actions[i]))
            assert np.array_equal(out[i], obs_i.astype(np.float64)), (t, i)
            assert (rewards[i], terminated[i], truncated[i]) == (reward, term, trunc), (t, i)
            state[i] = obs_i
            if term or trunc:
                episodes += 1
                truncations += trunc
                seed = int(rng.integers(2**31 - 1))
                state[i], _ = env.reset(seed=seed)
                np.testing.assert_array_equal(lockstep.reset(i, seed), state[i])
    assert episodes > 40 and truncations >= 10


def test_lockstep_replay_and_keep() -> None:
    envs = CartPoleLockstep([gym.make("CartPole-v1") for _ in range(3)])
    for i in range(3):
        envs.reset(i, 10 + i)
    out = np.zeros((3, 4))
    actions = [[1, 0, 1, 1, 0, 0, 1], [0, 0, 1, 0, 1, 1, 1], [1, 1, 0, 0, 1, 0, 1]]
    for t in range(7):
        envs.step(np.array([a[t] for a in actions]), out)
    other = CartPoleLockstep([gym.make("CartPole-v1") for _ in range(3)])
    np.testing.assert_array_equal(other.replay(1, 11, actions[1]), out[1].astype(np.float32))
    np.testing.assert_array_equal(other.state[:, 1], envs.state[:, 1])
    envs.keep([0, 2])
    assert len(envs) == 2 and envs.state.shape == (4, 2)
    np.testing.assert_array_equal(envs.state[:, 1].astype(np.float32), out[2])


def test_lockstep_applies_only_to_plain_cartpole() -> None:
    assert cartpole_lockstep_applies(gym.make("CartPole-v1"))
    assert not cartpole_lockstep_applies(gym.make("CartPole-v1", sutton_barto_reward=True))
    assert not cartpole_lockstep_applies(TransformReward(gym.make("CartPole-v1"), lambda r: 2 * r))
    assert not cartpole_lockstep_applies(gym.make("CartPole-v1", max_episode_steps=None).unwrapped)
    assert not cartpole_lockstep_applies(gym.make("Acrobot-v1"))
    assert isinstance(member_envs([gym.make("CartPole-v1") for _ in range(3)], lockstep=True), CartPoleLockstep)
    assert isinstance(member_envs([gym.make("CartPole-v1") for _ in range(3)], lockstep=False), GymEnvs)
    assert isinstance(member_envs([gym.make("CartPole-v1")], lockstep=True), GymEnvs)  # too few to gain


def _acrobot_settings(env: gym.Env, settings: dict) -> gym.Env:
    for name, value in settings.items():
        setattr(env.unwrapped, name, value)
    return env


@pytest.mark.parametrize("settings, kwargs", [
    ({}, {}),
    ({"book_or_nips": "nips"}, {}),
    ({"torque_noise_max": 0.4}, {}),
    # other constants (unit masses skipped as factors in the default case are multiplied here) and a
    # short time limit
    ({"dt": 0.25, "LINK_MASS_2": 1.3, "LINK_COM_POS_1": 0.4, "LINK_MOI": 0.8}, {"max_episode_steps": 120}),
])
def test_lockstep_acrobot_is_bit_identical_to_the_gym_env(settings: dict, kwargs: dict) -> None:
    S = 3
    reference = [_acrobot_settings(gym.make("Acrobot-v1", **kwargs), settings) for _ in range(S)]
    lockstep = member_envs([_acrobot_settings(gym.make("Acrobot-v1", **kwargs), settings) for _ in range(S)],
                           lockstep=True)
    assert isinstance(lockstep, AcrobotLockstep)
    rng = np.random.default_rng(7)
    for i, env in enumerate(reference):
        seed = int(rng.integers(2**31 - 1))
        np.testing.assert_array_equal(lockstep.reset(i, seed), env.reset(seed=seed)[0])
    out = np.zeros((S, 6))
    ends = {"terminated": 0, "truncated": 0}
    for t in range(2500):
        # torque with the second joint's velocity swings the tip up (terminations in ~90 steps); every
        # third step random; members 1 and 2 pump only in the first half (time-limit truncations)
        actions = np.where(out[:, 5] > 0, 2, 0)
        if t % 3 == 0 or t > 1250:
            actions[1:] = rng.integers(3, size=S - 1)
        rewards, terminated, truncated = lockstep.step(actions, out)
        for i, env in enumerate(reference):
            obs, reward, term, trunc, _ = env.step(int(actions[i]))
            assert np.array_equal(out[i], obs.astype(np.float64)), (t, i)
            assert (rewards[i], terminated[i], truncated[i]) == (reward, term, trunc), (t, i)
            if term or trunc:
                ends["terminated"] += term
                ends["truncated"] += trunc
                seed = int(rng.integers(2**31 - 1))
                np.testing.assert_array_equal(lockstep.reset(i, seed), env.reset(seed=seed)[0])
    assert ends["terminated"] >= 10 and ends["truncated"] >= 2, ends


def test_lockstep_acrobot_replay_and_keep() -> None:
    def make() -> gym.Env:
        return _acrobot_settings(gym.make("Acrobot-v1"), {"torque_noise_max": 0.2})

    envs = AcrobotLockstep([make() for _ in range(3)])
    for i in range(3):
        envs.reset(i, 30 + i)
    out = np.zeros((3, 6))
    actions = np.random.default_rng(1).integers(3, size=(9, 3))
    for step in actions:
        envs.step(step, out)
    other = AcrobotLockstep([make() for _ in range(3)])
    np.testing.assert_array_equal(other.replay(1, 31, actions[:, 1].tolist()), out[1].astype(np.float32))
    np.testing.assert_array_equal(other.state[:, 1], envs.state[:, 1])
    assert other.elapsed[1] == 9
    envs.keep([0, 2])
    assert len(envs) == 2 and envs.elapsed.tolist() == [9, 9]
    step_out = np.zeros((2, 6))
    envs.step(np.array([0, 2]), step_out)
    reference = make()
    reference.reset(seed=32)
    for a in actions[:, 2]:
        obs = reference.step(int(a))[0]
    np.testing.assert_array_equal(obs, out[2])
    np.testing.assert_array_equal(reference.step(2)[0], step_out[1])


class _OwnAcrobot(AcrobotEnv):
    """An Acrobot subclass (it may change the dynamics): the lockstep does not apply."""


def test_acrobot_lockstep_applies_only_to_plain_acrobot() -> None:
    assert acrobot_lockstep_applies(gym.make("Acrobot-v1"))
    assert not acrobot_lockstep_applies(gym.make("Acrobot-v1", render_mode="rgb_array"))
    assert not acrobot_lockstep_applies(TransformReward(gym.make("Acrobot-v1"), lambda r: 2 * r))
    assert not acrobot_lockstep_applies(gym.make("Acrobot-v1", max_episode_steps=None).unwrapped)
    assert not acrobot_lockstep_applies(gym.wrappers.TimeLimit(_OwnAcrobot(), 500))
    replaced = gym.make("Acrobot-v1")
    replaced.unwrapped._dsdt = lambda s: (0.0,) * 5
    assert not acrobot_lockstep_applies(replaced)
    assert not acrobot_lockstep_applies(gym.make("CartPole-v1"))
    assert isinstance(member_envs([gym.make("Acrobot-v1") for _ in range(2)], lockstep=True), AcrobotLockstep)
    assert isinstance(member_envs([gym.make("Acrobot-v1") for _ in range(2)], lockstep=False), GymEnvs)
    assert isinstance(member_envs([gym.make("Acrobot-v1")], lockstep=True), GymEnvs)  # too few to gain
    # members whose settings differ are stepped one by one
    mixed = [gym.make("Acrobot-v1"), _acrobot_settings(gym.make("Acrobot-v1"), {"book_or_nips": "nips"})]
    assert isinstance(member_envs(mixed, lockstep=True), GymEnvs)
    with pytest.raises(ValueError, match="same settings"):
        AcrobotLockstep(mixed)


@pytest.mark.parametrize("env_id, kwargs", [
    ("Hopper-v5", {}),
    ("HalfCheetah-v5", {"max_episode_steps": 150}),
    # other constants and a short time limit: terminations and truncations both occur
    ("Hopper-v5", {"max_episode_steps": 60, "ctrl_cost_weight": 0.3, "healthy_reward": 0.5,
                   "exclude_current_positions_from_observation": False}),
    ("Hopper-v5", {"max_episode_steps": 80, "terminate_when_unhealthy": False}),
])
def test_lockstep_mujoco_is_bit_identical_to_the_gym_env(env_id: str, kwargs: dict) -> None:
    S = 3
    reference = [gym.make(env_id, **kwargs) for _ in range(S)]
    lockstep = member_envs([gym.make(env_id, **kwargs) for _ in range(S)], lockstep=True)
    assert isinstance(lockstep, MujocoLockstep)
    rng = np.random.default_rng(5)
    for i, env in enumerate(reference):
        seed = int(rng.integers(2**31 - 1))
        np.testing.assert_array_equal(lockstep.reset(i, seed), env.reset(seed=seed)[0])
    out = np.zeros((S, reference[0].observation_space.shape[0]))
    act_dim = reference[0].action_space.shape[0]
    ends = {"terminated": 0, "truncated": 0}
    for t in range(1500):
        # mostly in the action box, every 7th step far outside it (MuJoCo clamps, the cost does not)
        actions = rng.uniform(-1.0, 1.0, (S, act_dim)) * (3.0 if t % 7 == 0 else 0.7)
        slots = None if t % 5 else [0, 2]  # evaluation steps only the members still running
        rewards, terminated, truncated = lockstep.step(actions, out, slots)
        for i, env in enumerate(reference):
            if slots is not None and i not in slots:
                continue
            obs, reward, term, trunc, _ = env.step(actions[i])
            assert np.array_equal(out[i], obs), (t, i)
            assert (rewards[i], terminated[i], truncated[i]) == (reward, term, trunc), (t, i)
            if term or trunc:
                ends["terminated"] += term
                ends["truncated"] += trunc
                seed = int(rng.integers(2**31 - 1))
                np.testing.assert_array_equal(lockstep.reset(i, seed), env.reset(seed=seed)[0])
    if env_id == "HalfCheetah-v5":
        assert ends["terminated"] == 0 and ends["truncated"] >= 20
    elif kwargs.get("terminate_when_unhealthy", True):
        assert ends["terminated"] > 20 and (ends["truncated"] > 0) == ("max_episode_steps" in kwargs)
    else:
        assert ends["terminated"] == 0 and ends["truncated"] >= 15


def test_lockstep_mujoco_replay_and_keep() -> None:
    envs = MujocoLockstep([gym.make("Hopper-v5") for _ in range(3)])
    for i in range(3):
        envs.reset(i, 20 + i)
    actions = np.random.default_rng(0).uniform(-1, 1, (6, 3, 3))
    out = np.zeros((3, 11))
    for step in actions:
        envs.step(step, out)
    other = MujocoLockstep([gym.make("Hopper-v5") for _ in range(3)])
    np.testing.assert_array_equal(other.replay(1, 21, list(actions[:, 1])), out[1])
    assert other.elapsed[1] == 6
    envs.keep([0, 2])
    assert len(envs) == 2 and envs.elapsed.tolist() == [6, 6]
    before = out[[0, 2]].copy()
    step_out = np.zeros((2, 11))
    envs.step(np.zeros((2, 3)), step_out)
    reference = gym.make("Hopper-v5")
    reference.reset(seed=22)
    for a in actions[:, 2]:
        obs = reference.step(a)[0]
    np.testing.assert_array_equal(obs, before[1])
    np.testing.assert_array_equal(reference.step(np.zeros(3))[0], step_out[1])


def test_mujoco_lockstep_applies_only_to_plain_v5_hopper_and_halfcheetah() -> None:
    assert mujoco_lockstep_applies(gym.make("Hopper-v5"))
    assert mujoco_lockstep_applies(gym.make("HalfCheetah-v5", forward_reward_weight=2.0))
    assert not mujoco_lockstep_applies(gym.make("Hopper-v4"))
    assert not mujoco_lockstep_applies(gym.make("Walker2d-v5"))
    assert not mujoco_lockstep_applies(gym.make("Hopper-v5", render_mode="rgb_array"))
    assert not mujoco_lockstep_applies(TransformReward(gym.make("Hopper-v5"), lambda r: 2 * r))
    assert not mujoco_lockstep_applies(gym.make("Hopper-v5", max_episode_steps=None).unwrapped)
    assert isinstance(member_envs([gym.make("Hopper-v5")], lockstep=True), MujocoLockstep)
    assert isinstance(member_envs([gym.make("Hopper-v5")], lockstep=False), GymEnvs)
    # members whose envs differ are stepped one by one
    mixed = [gym.make("Hopper-v5"), gym.make("Hopper-v5", healthy_reward=2.0)]
    assert isinstance(member_envs(mixed, lockstep=True), GymEnvs)
    with pytest.raises(ValueError, match="same settings"):
        MujocoLockstep(mixed)


def test_action_draws_in_one_call_equal_one_draw_per_step() -> None:
    # the learner draws a rollout's uniforms / normals at once; PPOTrainer draws one per step
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    assert np.array_equal([a.random() for _ in range(500)], b.random(500))
    assert np.array_equal(np.stack([a.standard_normal(3) for _ in range(500)]), b.standard_normal((500, 3)))
    assert a.bit_generator.state == b.bit_generator.state


def stacked_policy(actors: list[torch.nn.Module], layout: Layout, low: np.ndarray | None = None,
                   high: np.ndarray | None = None) -> _Policy:
    extras = [a.log_std.detach().numpy() if low is not None else None for a in actors]
    flat = np.stack([layout.from_torch(a.net, e) for a, e in zip(actors, extras)])
    weights, biases, log_std = layout.views(flat)
    return _Policy(weights, biases, log_std, low, high)


@pytest.mark.parametrize("n_actions", [1, 2, 3, 12])  # up to 8 column by column, beyond with reductions
def test_batched_discrete_sampling_is_numpy_actors_sampling(n_actions: int) -> None:
    torch.manual_seed(0)
    actors = [DiscreteActor(4, n_actions, 128) for _ in range(5)]
    policy = stacked_policy(actors, Layout([4, 64, 128, 64, n_actions]))
    singles = [NumpyActor(a) for a in actors]
    rng = np.random.default_rng(1)
    for _ in range(300):
        obs = rng.normal(scale=3.0, size=(5, 4)).astype(np.float32)
        uniforms = rng.random(5)
        logits = policy.forward(obs)
        ours = policy.sample_discrete(logits.copy(), uniforms.astype(np.float32))
        for i, single in enumerate(singles):
            np.testing.assert_array_equal(logits[i], single.mlp(obs[i]))
            assert ours[i] == single.sample(obs[i], _Fixed(uniforms[i]))
            assert int(logits[i].argmax()) == single.deterministic(obs[i])


def test_batched_continuous_sampling_is_numpy_actors_sampling() -> None:
    torch.manual_seed(0)
    low, high = np.array([-1.0, -2.0, 0.0]), np.array([1.0, 2.0, 3.0])
    actors = [TanhGaussianActor(11, 3, 32, low, high) for _ in range(4)]
    policy = stacked_policy(actors, Layout([11, 32, 32, 32, 3], extra=3), low, high)
    singles = [NumpyActor(a, low, high) for a in actors]
    rng = np.random.default_rng(2)
    for _ in range(200):
        obs = rng.normal(size=(4, 11)).astype(np.float32)
        noise = rng.standard_normal((4, 3))
        ours = policy.sample_continuous(policy.forward(obs), noise)
        env_actions = policy.to_env(ours)
        for i, single in enumerate(singles):
            theirs = single.sample(obs[i], _Fixed(noise[i]))
            np.testing.assert_array_equal(ours[i], theirs)
            np.testing.assert_array_equal(env_actions[i], single.to_env(theirs))


class _Fixed:
    """A stand-in for the action-sampling generator that returns a given draw (NumpyActor calls random()
    or standard_normal(n) once per action)."""

    def __init__(self, value: float | np.ndarray) -> None:
        self.value = value

    def random(self) -> float:
        return float(self.value)

    def standard_normal(self, n: int) -> np.ndarray:
        return np.asarray(self.value)


@pytest.mark.parametrize("env_id, lockstep", [("CartPole-v1", True), ("Pendulum-v1", False), ("Hopper-v5", True),
                                             ("Acrobot-v1", True)])
def test_a_members_rollout_is_its_own_gym_episodes(env_id: str, lockstep: bool) -> None:
    # Acrobot's untrained episodes run to the 500-step limit
    config = PPOConfig(env_id=env_id, rollout_steps=1100 if env_id == "Acrobot-v1" else 450, minibatch_size=64,
                       d_model=32)
    trainer = SeedBatchTrainer.from_seeds(config, [4, 9, 2], lockstep_envs=lockstep)
    assert isinstance(trainer._envs, (CartPoleLockstep, MujocoLockstep, AcrobotLockstep)) == lockstep
    rollouts, finished = trainer.collect_rollout()
    for slot, seed in enumerate((4, 9, 2)):
        env = gym.make(env_id)
        rng_env = np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[3])
        obs, _ = env.reset(seed=int(rng_env.integers(2**31 - 1)))
        returns, total = [], 0.0
        for t in range(config.rollout_steps):
            # stored as float32, as the single-seed trainer stores it
            np.testing.assert_array_equal(rollouts.obs[slot, t], obs.astype(np.float32))
            action = rollouts.actions[slot, t]
            if trainer.continuous:
                action = trainer.low + (np.tanh(action, dtype=np.float64) + 1.0) * (trainer.high - trainer.low) / 2
            else:
                action = int(action)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            assert rollouts.rewards[slot, t] == reward and rollouts.terminated[slot, t] == terminated
            assert rollouts.episode_end[slot, t] == (terminated or truncated)
            # the final observation of an episode, not the next episode's first
            np.testing.assert_array_equal(rollouts.next_obs[slot, t], obs.astype(np.float32))
            if terminated or truncated:
                returns.append(total)
                total = 0.0
                obs, _ = env.reset(seed=int(rng_env.integers(2**31 - 1)))
        assert finished[slot] == returns and len(returns) >= 2
