"""GAE against hand-computed values, with a termination, a truncation and a rollout-end bootstrap."""

import numpy as np
import pytest

from trainables.ppo.gae import compute_gae, normalize


def test_gae_matches_hand_computation_with_truncation_and_termination() -> None:
    # t0 -> s1 (V=1); t1 is a time-limit truncation whose final observation has V=10;
    # t2 -> s3 (V=2); t3 terminates (its next value, 7, must be ignored).
    rewards = np.array([1.0, 2.0, 3.0, 4.0])
    values = np.array([0.5, 1.0, 1.5, 2.0])
    next_values = np.array([1.0, 10.0, 2.0, 7.0])
    terminated = np.array([False, False, False, True])
    episode_end = np.array([False, True, False, True])
    gamma, lam = 0.9, 0.5
    # By hand: deltas = [1 + .9*1 - .5, 2 + .9*10 - 1, 3 + .9*2 - 1.5, 4 - 2] = [1.4, 10, 3.3, 2]
    # A3 = 2; A2 = 3.3 + .45*2 = 4.2; A1 = 10 (episode ends, recursion cut); A0 = 1.4 + .45*10 = 5.9
    result = compute_gae(rewards, values, next_values, terminated, episode_end, gamma, lam)
    np.testing.assert_allclose(result.advantages, [5.9, 10.0, 4.2, 2.0])
    np.testing.assert_allclose(result.returns, [6.4, 11.0, 5.7, 4.0])


def test_truncation_bootstraps_but_termination_does_not() -> None:
    args = dict(rewards=np.array([1.0]), values=np.array([0.0]), next_values=np.array([5.0]),
                episode_end=np.array([True]), gamma=0.5, gae_lambda=0.9)
    truncated = compute_gae(terminated=np.array([False]), **args)
    terminated = compute_gae(terminated=np.array([True]), **args)
    assert truncated.advantages[0] == pytest.approx(1.0 + 0.5 * 5.0)
    assert terminated.advantages[0] == pytest.approx(1.0)


def test_rollout_end_bootstraps_from_next_value_and_lambda_one_gives_discounted_returns() -> None:
    rewards = np.array([1.0, 1.0, 1.0])
    values = np.zeros(3)
    next_values = np.array([0.0, 0.0, 4.0])  # V(s_T) = 4 after the rollout's last step
    none = np.zeros(3, dtype=bool)
    result = compute_gae(rewards, values, next_values, none, none, gamma=0.5, gae_lambda=1.0)
    # lambda = 1 and V = 0 inside: A_t is the discounted return bootstrapped with V(s_T).
    np.testing.assert_allclose(result.advantages, [1 + 0.5 + 0.25 + 0.125 * 4, 1 + 0.5 + 0.25 * 4, 1 + 0.5 * 4])


def test_normalize_zero_mean_unit_std() -> None:
    adv = normalize(np.array([1.0, 2.0, 3.0, 10.0]))
    assert adv.mean() == pytest.approx(0.0, abs=1e-12)
    assert adv.std() == pytest.approx(1.0, rel=1e-6)


def test_gae_recursion_is_bitwise_the_numpy_element_loop() -> None:
    # compute_gae runs its recursion on Python floats; it must give the bits of the plain numpy loop.
    rng = np.random.default_rng(0)
    T = 500
    rewards, values, next_values = rng.standard_normal(T), rng.standard_normal(T), rng.standard_normal(T)
    episode_end = rng.random(T) < 0.05
    terminated = episode_end & (rng.random(T) < 0.5)
    gamma, lam = 0.995, 0.96
    deltas = rewards + gamma * next_values * (1.0 - terminated.astype(np.float64)) - values
    carry = 1.0 - episode_end.astype(np.float64)
    expected = np.empty(T)
    last = 0.0
    for t in range(T - 1, -1, -1):
        last = deltas[t] + gamma * lam * carry[t] * last
        expected[t] = last
    result = compute_gae(rewards, values, next_values, terminated, episode_end, gamma, lam)
    np.testing.assert_array_equal(result.advantages, expected)
    np.testing.assert_array_equal(result.returns, expected + values)


@pytest.mark.parametrize("bootstrap", [True, False])
def test_truncation_bootstrap_switch_by_value(bootstrap: bool) -> None:
    # Real CartPole with a 12-step time limit: at an episode end the lambda-recursion stops, so the return
    # there is one TD step: r + gamma V(final obs) for a truncation with truncation_bootstrap=True, and
    # r alone with False (the notebooks' behaviour) and for every termination.
    import gymnasium as gym
    import torch

    from trainables.ppo.config import PPOConfig
    from trainables.ppo.trainer import PPOTrainer

    trainer = PPOTrainer(PPOConfig(rollout_steps=200, minibatch_size=20, seed=5, truncation_bootstrap=bootstrap),
                         env_factory=lambda env_id: gym.make(env_id, max_episode_steps=12))
    rollout, _ = trainer.collect_rollout()
    batch, _ = trainer.prepare_batch(rollout)
    returns = batch.returns.double().numpy()
    with torch.no_grad():
        final_values = trainer.critic(torch.as_tensor(rollout.next_obs)).double().numpy()
    truncated = np.flatnonzero(rollout.episode_end & ~rollout.terminated)
    terminated = np.flatnonzero(rollout.terminated)
    assert len(truncated) >= 5 and len(terminated) >= 1 and np.all(np.abs(final_values[truncated]) > 1e-3)
    expected = rollout.rewards[truncated] + (0.99 * final_values[truncated] if bootstrap else 0.0)
    np.testing.assert_allclose(returns[truncated], expected, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(returns[terminated], rollout.rewards[terminated], rtol=1e-6, atol=1e-6)
    trainer.close()
