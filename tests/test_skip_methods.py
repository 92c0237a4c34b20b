"""Methods 1 and 2: stored counts, summed rewards and the gap distribution, as the paper describes them.

CartPole pays 1 per step, so a stored transition's summed reward is the number of steps it stands for.
"""

import numpy as np
import pytest

from trainables.ppo.config import PPOConfig
from trainables.ppo.trainer import PPOTrainer


def collect(method: str, k: int, rollouts: int = 3, seed: int = 0):
    trainer = PPOTrainer(PPOConfig(method=method, skip_k=k, rollout_steps=1400, minibatch_size=32, seed=seed))
    out = [trainer.collect_rollout()[0] for _ in range(rollouts)]
    pending = trainer._pending_reward
    trainer.close()
    return out, pending


def segments(rollouts) -> list[np.ndarray]:
    """Summed rewards of the stored transitions, split into episodes."""
    rewards = np.concatenate([r.rewards for r in rollouts])
    ends = np.concatenate([r.episode_end for r in rollouts])
    cuts = np.flatnonzero(ends) + 1
    return [s for s in np.split(rewards, cuts)[:-1]]  # drop the unfinished episode


@pytest.mark.parametrize("method", ["skip_k", "random_skip_k"])
def test_no_reward_is_lost(method: str) -> None:
    rollouts, pending = collect(method, 3)
    assert sum(r.rewards.sum() for r in rollouts) + pending == 3 * 1400


def test_method1_stores_every_kth_step_and_always_the_episode_end() -> None:
    k = 3
    rollouts, _ = collect("skip_k", k)
    episodes = segments(rollouts)
    assert len(episodes) > 5
    for ep in episodes:
        # First step of the episode stored on its own (s0), then r_{1..3} summed into s3, and so on;
        # the last stored transition is the episode end, standing for 1..K steps.
        assert ep[0] == 1 and np.all(ep[1:-1] == k) and 1 <= ep[-1] <= k
        length = ep.sum()
        assert len(ep) == 1 + int(np.ceil((length - 1) / k))
    stored = sum(len(r.rewards) for r in rollouts)
    assert 3 * 1400 / k <= stored <= 3 * 1400 / k + len(episodes) + 3


def test_method2_gaps_are_k_or_k_plus_one_half_the_time_each() -> None:
    k = 2
    rollouts, _ = collect("random_skip_k", k, rollouts=4)
    gaps = np.concatenate([ep[1:-1] for ep in segments(rollouts)])
    assert set(np.unique(gaps)) == {k, k + 1}
    share_k = np.mean(gaps == k)
    # Binomial with n > 1000 gaps: the share of K is 0.5 within a few standard errors.
    assert len(gaps) > 1000 and abs(share_k - 0.5) < 4 * np.sqrt(0.25 / len(gaps))
    # The gaps rotate: consecutive gaps are not a fixed pattern.
    assert np.mean(gaps[1:] != gaps[:-1]) > 0.3


def test_k_equal_one_is_vanilla_collection() -> None:
    rollouts, _ = collect("skip_k", 1, rollouts=1)
    assert len(rollouts[0].rewards) == 1400 and np.all(rollouts[0].rewards == 1)
