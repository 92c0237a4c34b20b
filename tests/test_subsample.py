"""Method 3: floor(p*T) unique indices drawn once per update, after GAE on the full rollout."""

import math

import numpy as np
import torch

from trainables.ppo.config import PPOConfig
from trainables.ppo.gae import compute_gae, normalize
from trainables.ppo.trainer import PPOTrainer


def test_subsample_size_and_uniqueness() -> None:
    trainer = PPOTrainer(PPOConfig(method="subsample", subsample_fraction=0.75))
    for _ in range(5):
        idx = trainer.update_indices(1400)
        assert len(idx) == math.floor(0.75 * 1400) == 1050
        assert len(np.unique(idx)) == 1050 and idx.min() >= 0 and idx.max() < 1400
    # A fresh subset every update.
    assert not np.array_equal(trainer.update_indices(1400), trainer.update_indices(1400))
    trainer.close()


def test_advantages_come_from_the_full_rollout() -> None:
    trainer = PPOTrainer(PPOConfig(method="subsample", subsample_fraction=0.5, rollout_steps=400))
    rollout, _ = trainer.collect_rollout()
    batch, _ = trainer.prepare_batch(rollout)
    with torch.no_grad():
        values = trainer.critic(torch.as_tensor(rollout.obs)).double().numpy()
        next_values = trainer.critic(torch.as_tensor(rollout.next_obs)).double().numpy()
    full = compute_gae(rollout.rewards, values, next_values, rollout.terminated, rollout.episode_end, 0.99, 0.98)
    np.testing.assert_allclose(batch.advantages.numpy(), normalize(full.advantages), rtol=1e-5, atol=1e-5)
    # GAE recomputed on the kept subset alone would be different: subsampling must come after GAE.
    idx = trainer.update_indices(400)
    on_subset = compute_gae(rollout.rewards[idx], values[idx], next_values[idx], rollout.terminated[idx],
                            rollout.episode_end[idx], 0.99, 0.98)
    assert not np.allclose(normalize(on_subset.advantages), batch.advantages.numpy()[idx], atol=1e-3)
    trainer.close()


def test_dropped_transitions_never_enter_the_gradient_update() -> None:
    trainer = PPOTrainer(PPOConfig(method="subsample", subsample_fraction=0.75, update_epochs=3))
    rollout, _ = trainer.collect_rollout()
    batch, _ = trainer.prepare_batch(rollout)
    idx = trainer.update_indices(len(rollout.rewards))
    dropped = np.setdiff1d(np.arange(len(rollout.rewards)), idx)
    batch.advantages[dropped] = float("nan")  # poison the dropped ones
    batch.returns[dropped] = float("nan")
    result = trainer.update(batch, idx)
    assert all(math.isfinite(v) for v in result.metrics.values()) and np.isfinite(result.steps).all()
    for p in [*trainer.actor.parameters(), *trainer.critic.parameters()]:
        assert torch.isfinite(p).all()
    trainer.close()


def test_kept_transitions_metric() -> None:
    for method, p, kept in (("vanilla", 1.0, 1400), ("subsample", 0.75, 1050), ("subsample", 0.5, 700),
                            ("steps_matched", 0.5, 1400)):
        trainer = PPOTrainer(PPOConfig(method=method, subsample_fraction=p, total_steps=1400))
        assert trainer.train_iteration()["kept_transitions"] == kept
        trainer.close()
