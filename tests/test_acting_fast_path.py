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


# The per-step code reuses scratch arrays and works in place; these references are the plain
# formulas it replaces, and the fast path must give the same bits for a fixed seed.
def plain_sample(actor: NumpyActor, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray | int:
    out = actor.mlp.forward_plain(obs)
    if actor.continuous:
        return out + actor.std * rng.standard_normal(out.shape[0]).astype(np.float32)
    z = np.exp(out - out.max())
    cdf = np.cumsum(z)
    return int(min(np.searchsorted(cdf, rng.random() * cdf[-1], side="right"), len(cdf) - 1))


def plain_to_env(actor: NumpyActor, u: np.ndarray) -> np.ndarray:
    return actor.low + (np.tanh(u.astype(np.float64)) + 1.0) * actor.half_range


def test_discrete_fast_path_is_bitwise_the_plain_one() -> None:
    trainer = PPOTrainer(PPOConfig(env_id="LunarLander-v3", seed=6))
    actor = NumpyActor(trainer.actor)
    obs = (3.0 * np.random.default_rng(3).standard_normal((500, 8))).astype(np.float32)
    for o in obs:
        np.testing.assert_array_equal(actor.mlp(o), actor.mlp.forward_plain(o))
    rng_fast, rng_plain = np.random.default_rng(4), np.random.default_rng(4)
    fast = [actor.sample(o, rng_fast) for o in obs]
    assert fast == [plain_sample(actor, o, rng_plain) for o in obs]
    assert all(isinstance(a, int) for a in fast) and len(set(fast)) > 1
    assert [actor.deterministic(o) for o in obs] == [int(np.argmax(actor.mlp.forward_plain(o))) for o in obs]
    trainer.close()


def test_continuous_fast_path_is_bitwise_the_plain_one() -> None:
    trainer = PPOTrainer(PPOConfig(**paper_preset("Hopper-v5", 0.75) | {"seed": 7}))
    actor = NumpyActor(trainer.actor, trainer.low, trainer.high)
    obs = (3.0 * np.random.default_rng(5).standard_normal((500, trainer.obs_dim))).astype(np.float32)
    rng_fast, rng_plain = np.random.default_rng(6), np.random.default_rng(6)
    for o in obs:
        u_fast, u_plain = actor.sample(o, rng_fast), plain_sample(actor, o, rng_plain)
        assert u_fast.dtype == np.float32
        np.testing.assert_array_equal(u_fast, u_plain)
        np.testing.assert_array_equal(actor.to_env(u_fast), plain_to_env(actor, u_plain))
        np.testing.assert_array_equal(actor.deterministic(o), actor.mlp.forward_plain(o))
    trainer.close()


def test_numpy_mlp_outputs_are_not_scratch_buffers() -> None:
    trainer = PPOTrainer(PPOConfig(seed=8))
    mlp = NumpyActor(trainer.actor).mlp
    a, b = np.ones(4, dtype=np.float32), np.full(4, -2.0, dtype=np.float32)
    out_a = mlp(a)
    kept = out_a.copy()
    out_b = mlp(b)
    assert out_a is not out_b
    np.testing.assert_array_equal(out_a, kept)  # the second call did not overwrite the first output
    batch = mlp(np.stack([a, b]))  # a batch takes the plain path
    assert batch.shape == (2, 2)
    trainer.close()
