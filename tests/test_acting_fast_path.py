"""The numpy acting path gives what the torch networks give (outputs, log-probs, sampled actions)."""

import numpy as np
import torch

from trainables.ppo.config import PPOConfig
from trainables.ppo.networks import NumpyActor
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import PPOTrainer


def test_discrete_numpy_actor_samples_what_torch_probabilities_give() -> None:
    trainer = PPOTrainer(PPOConfig(env_id="LunarLander-v3", seed=4))
    actor = NumpyActor(trainer.actor)
    obs = np.random.default_rng(0).standard_normal((200, 8)).astype(np.float32)
    with torch.no_grad():
        logits = trainer.actor.net(torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(np.stack([actor.mlp(o) for o in obs]), logits, rtol=1e-5, atol=1e-5)
    probs = torch.softmax(torch.as_tensor(logits), -1).numpy()
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    for o, p in zip(obs, probs):
        sampled = actor.sample(o, rng_a)
        expected = int(np.searchsorted(np.cumsum(p), rng_b.random(), side="right"))
        assert sampled == min(expected, 3)
    assert [actor.deterministic(o) for o in obs] == list(logits.argmax(-1))
    trainer.close()


def test_continuous_numpy_actor_matches_torch_and_batched_log_probs() -> None:
    trainer = PPOTrainer(PPOConfig(**paper_preset("Hopper-v5") | {"seed": 5}))
    actor = NumpyActor(trainer.actor, trainer.low, trainer.high)
    obs = np.random.default_rng(0).standard_normal((100, trainer.obs_dim)).astype(np.float32)
    rng_a, rng_b = np.random.default_rng(2), np.random.default_rng(2)
    u = np.stack([actor.sample(o, rng_a) for o in obs])
    with torch.no_grad():
        mean = trainer.actor.net(torch.as_tensor(obs)).numpy()
        std = trainer.actor.clamped_log_std().exp().numpy()
    noise = np.stack([rng_b.standard_normal(trainer.act_dim) for _ in obs]).astype(np.float32)
    np.testing.assert_allclose(u, mean + std * noise, rtol=1e-5, atol=1e-5)
    # The batched torch pass scores exactly the stored pre-tanh samples.
    with torch.no_grad():
        batched = trainer.actor.evaluate(torch.as_tensor(obs), torch.as_tensor(u)).log_prob.numpy()
        single = [float(trainer.actor.evaluate(torch.as_tensor(o[None]), torch.as_tensor(a[None])).log_prob)
                  for o, a in zip(obs, u)]
    np.testing.assert_allclose(batched, single, rtol=1e-5, atol=1e-5)
    env_action = actor.to_env(u[0])
    assert np.all(env_action >= trainer.low) and np.all(env_action <= trainer.high)
    trainer.close()
