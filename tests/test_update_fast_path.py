"""The update's fast path (one gather per epoch, statistics kept as tensors, multi-tensor optimizers, one
host sync) gives exactly what the plain per-minibatch loop with single-tensor optimizers gives."""

import math

import numpy as np
import pytest
import torch

from trainables.ppo import metrics as M
from trainables.ppo.config import PPOConfig
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import Batch, PPOTrainer


def plain_minibatches(order: np.ndarray, c: PPOConfig) -> list[np.ndarray]:
    """The minibatches of one epoch, written out from docs/metrics.md's method table."""
    if c.method == "steps_matched":
        n = math.ceil(math.floor(c.subsample_fraction * len(order)) / c.minibatch_size)
        return np.array_split(order, n)
    return [order[start:start + c.minibatch_size] for start in range(0, len(order), c.minibatch_size)]


def plain_update(trainer: PPOTrainer, batch: Batch, indices: np.ndarray) -> tuple[dict[str, float], list]:
    """The reference: index every minibatch, host syncs per minibatch, GradScaler always in, kl_after
    as the plain formula mean(r - 1 - log r). Returns the metrics and the per-step quantities."""
    c = trainer.config
    ent_coef, lr_factor = trainer._coefficients()
    for opt, lr in ((trainer.actor_opt, c.actor_lr), (trainer.critic_opt, c.critic_lr)):
        for group in opt.param_groups:
            group["lr"] = lr * lr_factor
    sums = {M.KL: 0.0, M.ENTROPY: 0.0, M.CRITIC_LOSS: 0.0, M.POLICY_LOSS: 0.0, M.CLIP_FRACTION: 0.0}
    steps: list[tuple[float, float, float, float]] = []

    def step(net: torch.nn.Module, opt: torch.optim.Optimizer, scaler: torch.amp.GradScaler,
             loss: torch.Tensor, max_norm: float) -> float:
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.unscale_(opt)
        norm = float(torch.nn.utils.clip_grad_norm_(net.parameters(), max_norm))
        scaler.step(opt)
        scaler.update()
        return norm

    trained: set[int] = set()
    for _ in range(c.update_epochs):
        epoch_indices = indices
        if c.method == "resampled":  # a fresh floor(p n) of all n every epoch, drawn as Method 3 draws
            keep = math.floor(c.subsample_fraction * len(indices))
            epoch_indices = indices[np.sort(trainer.rng_update.choice(len(indices), size=keep, replace=False))]
        order = trainer.rng_update.permutation(epoch_indices)
        trained.update(order.tolist())
        for rows in plain_minibatches(order, c):
            mb = torch.as_tensor(rows)
            obs, adv = batch.obs[mb], batch.advantages[mb]
            out = trainer.actor.evaluate(obs, batch.actions[mb])
            log_ratio = out.log_prob.float() - batch.old_log_prob[mb]
            ratio = log_ratio.exp()
            surrogate = torch.min(ratio * adv, ratio.clamp(1 - c.clip_coef, 1 + c.clip_coef) * adv)
            policy_loss = -surrogate.mean()
            entropy = out.entropy.float().mean()
            actor_norm = step(trainer.actor, trainer.actor_opt, trainer.actor_scaler,
                              policy_loss - ent_coef * entropy, c.actor_max_grad_norm)
            critic_loss = ((trainer.critic(obs).float() - batch.returns[mb]) ** 2).mean()
            critic_norm = step(trainer.critic, trainer.critic_opt, trainer.critic_scaler, critic_loss,
                               c.critic_max_grad_norm)
            with torch.no_grad():
                sums[M.KL] += float(-log_ratio.mean())
                sums[M.ENTROPY] += float(entropy)
                sums[M.CRITIC_LOSS] += float(critic_loss)
                sums[M.POLICY_LOSS] += float(policy_loss)
                sums[M.CLIP_FRACTION] += float(((ratio - 1.0).abs() > c.clip_coef).float().mean())
                steps.append((float(policy_loss), actor_norm, float(critic_loss), critic_norm))
    metrics = {k: v / len(steps) for k, v in sums.items()}
    metrics[M.KEPT_TRANSITIONS] = float(len(trained))
    with torch.no_grad():
        new = trainer.actor.evaluate(batch.obs, batch.actions).log_prob.double()
        r = torch.exp(new - batch.old_log_prob.double())
        metrics[M.KL_AFTER] = float((r - 1 - torch.log(r)).mean())
    return metrics, steps


def single_tensor_optimizers(trainer: PPOTrainer) -> None:
    """Replace the trainer's (still unused) optimizers by torch's CPU default, the per-parameter loop."""
    for name, net in (("actor_opt", trainer.actor), ("critic_opt", trainer.critic)):
        old = getattr(trainer, name)
        defaults = {k: v for k, v in old.defaults.items() if k in ("lr", "betas", "eps", "weight_decay")}
        setattr(trainer, name, type(old)(net.parameters(), foreach=False, **defaults))


CONFIGS = {
    "discrete subsample": dict(method="subsample", subsample_fraction=0.75, rollout_steps=700,
                               minibatch_size=64, update_epochs=2, seed=11),
    "discrete steps_matched": dict(method="steps_matched", subsample_fraction=0.6, rollout_steps=700,
                                   minibatch_size=64, update_epochs=2, seed=13),
    "continuous vanilla": paper_preset("Hopper-v5") | dict(rollout_steps=512, minibatch_size=64,
                                                          update_epochs=3, seed=12),
    "continuous steps_matched": paper_preset("Hopper-v5", 0.75, "steps_matched") | dict(
        rollout_steps=512, minibatch_size=64, update_epochs=2, seed=14),
    "discrete resampled": dict(method="resampled", subsample_fraction=0.6, rollout_steps=700,
                               minibatch_size=64, update_epochs=3, seed=15),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_fast_update_is_bitwise_the_plain_update(name: str) -> None:
    config = PPOConfig(**CONFIGS[name])
    fast, plain = PPOTrainer(config), PPOTrainer(config)
    single_tensor_optimizers(plain)
    for _ in range(2):  # the second update also compares the optimizers' running moments
        rollouts = [t.collect_rollout()[0] for t in (fast, plain)]
        batches = [t.prepare_batch(r)[0] for t, r in zip((fast, plain), rollouts)]
        indices = [t.update_indices(len(r.rewards)) for t, r in zip((fast, plain), rollouts)]
        np.testing.assert_array_equal(indices[0], indices[1])
        result = fast.update(batches[0], indices[0])
        expected, steps = plain_update(plain, batches[1], indices[1])
        kl_after = result.metrics.pop(M.KL_AFTER)
        # r - 1 - log r is computed as expm1(log r) - log r in the fast path: the same value, not the bits.
        assert kl_after == pytest.approx(expected.pop(M.KL_AFTER), rel=1e-9, abs=1e-15)
        assert result.metrics == expected
        np.testing.assert_array_equal(result.steps, np.array(steps, dtype=np.float64))
        for a, b in ((fast.actor, plain.actor), (fast.critic, plain.critic)):
            for (key, x), y in zip(a.state_dict().items(), b.state_dict().values()):
                assert torch.equal(x, y), key
    fast.close()
    plain.close()
