"""The steps-matched control: every transition, Method 3's number of optimizer steps, minibatch sizes that
differ by at most one. Counted on the real update: optimizer step hooks and index-coded observations."""

import math

import numpy as np
import pytest
import torch

from trainables.ppo.config import ConfigError, PPOConfig
from trainables.ppo.trainer import Batch, PPOTrainer

EPOCHS = 2


def index_coded_batch(trainer: PPOTrainer, n: int) -> Batch:
    """A batch of n CartPole-shaped transitions whose observation's first entry is its index."""
    rng = np.random.default_rng(0)
    obs = np.zeros((n, trainer.obs_dim), dtype=np.float32)
    obs[:, 0] = np.arange(n)
    obs_t = torch.as_tensor(obs)
    actions = torch.as_tensor(rng.integers(0, trainer.act_dim, n))
    with torch.no_grad():
        old = trainer.actor.evaluate(obs_t, actions).log_prob
    return Batch(obs_t, actions, old, torch.as_tensor(rng.standard_normal(n).astype(np.float32)),
                 torch.as_tensor(rng.standard_normal(n).astype(np.float32)))


def run_update(method: str, n: int, p: float, mb: int) -> tuple[int, int, list[list[int]], np.ndarray]:
    """One real update; returns (actor steps, critic steps, the indices of every minibatch in order, the
    indices that entered the update)."""
    trainer = PPOTrainer(PPOConfig(method=method, subsample_fraction=p, rollout_steps=n, minibatch_size=mb,
                                   update_epochs=EPOCHS, total_steps=10 * n, seed=1))
    counts = {"actor": 0, "critic": 0}
    trainer.actor_opt.register_step_post_hook(lambda *_: counts.__setitem__("actor", counts["actor"] + 1))
    trainer.critic_opt.register_step_post_hook(lambda *_: counts.__setitem__("critic", counts["critic"] + 1))
    minibatches: list[list[int]] = []
    # The update calls the critic on each minibatch and nowhere else.
    trainer.critic.register_forward_pre_hook(
        lambda _, args: minibatches.append(args[0][:, 0].round().long().tolist()))
    indices = trainer.update_indices(n)
    result = trainer.update(index_coded_batch(trainer, n), indices)
    assert np.isfinite(result.steps).all()
    trainer.close()
    return counts["actor"], counts["critic"], minibatches, indices


def expected_sizes(n: int, steps: int) -> list[int]:
    """numpy.array_split's sizes: the first n % steps are one larger."""
    return [len(part) for part in np.array_split(np.arange(n), steps)]


CASES = [
    # (N, p, minibatch_size, Method 3's steps per epoch, worked by hand)
    (1400, 0.75, 96, 11),  # floor(1050) / 96 = 10.9 -> 11; 1400 = 3 x 128 + 8 x 127
    (2048, 0.75, 256, 6),  # 1536 / 256 = 6 exactly; 2048 = 2 x 342 + 4 x 341
    (2048, 0.65, 256, 6),  # floor(1331.2) = 1331 -> 5.2 -> 6
    (1000, 0.5, 100, 5),  # 500 / 100 = 5; 1000 / 5 = 200 each, no remainder
    (700, 1.0, 64, 11),  # p = 1: vanilla's step count, balanced sizes 7 x 64 + 4 x 63
    (100, 0.96, 96, 1),  # one minibatch of all 100
    # floor, not round, of p * N: 1049.99 -> 1049 = one minibatch of 1049 (round: 1050 -> 2 steps)
    (1400, 1049.99 / 1400, 1049, 1),
    # p * N = 1050.5 exactly (p = 2101/4096): floor 1050 -> 1 step (round half up: 1051 -> 2 steps)
    (2048, 2101 / 4096, 1050, 1),
]


@pytest.mark.parametrize(("n", "p", "mb", "steps"), CASES)
def test_steps_matched_takes_method_3s_steps_on_every_transition(n: int, p: float, mb: int, steps: int) -> None:
    actor_steps, critic_steps, minibatches, indices = run_update("steps_matched", n, p, mb)
    assert actor_steps == critic_steps == EPOCHS * steps
    np.testing.assert_array_equal(indices, np.arange(n))
    sizes = expected_sizes(n, steps)
    assert max(sizes) - min(sizes) <= 1
    for epoch in range(EPOCHS):
        parts = minibatches[epoch * steps:(epoch + 1) * steps]
        assert [len(part) for part in parts] == sizes
        assert sorted(i for part in parts for i in part) == list(range(n))  # each transition once per epoch
    if p < 1:
        # Method 3 at the same p takes as many steps, on floor(p * N) transitions.
        m3_actor, m3_critic, m3_batches, m3_indices = run_update("subsample", n, p, mb)
        assert m3_actor == m3_critic == actor_steps
        assert len(m3_indices) == math.floor(p * n) == sum(len(b) for b in m3_batches[:steps])
        assert [len(b) for b in m3_batches[:steps - 1]] == [mb] * (steps - 1)  # all full but the last
        assert sorted(i for b in m3_batches[:steps] for i in b) == m3_indices.tolist()


def test_the_epochs_are_fresh_permutations() -> None:
    _, _, minibatches, _ = run_update("steps_matched", 1400, 0.75, 96)
    first, second = minibatches[0:11], minibatches[11:22]
    assert [i for b in first for i in b] != [i for b in second for i in b]


def test_config_counts_and_row() -> None:
    config = PPOConfig(method="steps_matched", subsample_fraction=0.75, total_steps=1400)
    assert (config.kept_per_update, config.minibatches_per_epoch) == (1400, 11)
    m3 = PPOConfig(method="subsample", subsample_fraction=0.75)
    assert (m3.kept_per_update, m3.minibatches_per_epoch) == (1050, 11)
    assert PPOConfig().minibatches_per_epoch == 15 and PPOConfig(method="skip_k").minibatches_per_epoch is None
    trainer = PPOTrainer(config)
    assert trainer.train_iteration()["kept_transitions"] == 1400
    trainer.close()


def test_p_too_small_for_one_minibatch_is_refused_for_steps_matched_too() -> None:
    with pytest.raises(ConfigError, match=r"floor\(0.05 \* 1400\) = 70 is smaller than minibatch_size=96"):
        PPOConfig(method="steps_matched", subsample_fraction=0.05)
