"""The update's fast path (one gather per epoch, statistics kept as tensors, multi-tensor optimizers) gives
exactly what the plain per-minibatch loop with single-tensor optimizers gives."""

import numpy as np
import pytest
import torch

from trainables.ppo import metrics as M
from trainables.ppo.config import PPOConfig
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import Batch, PPOTrainer


def plain_update(trainer: PPOTrainer, batch: Batch, indices: np.ndarray) -> dict[str, float]:
    """The reference: index every minibatch, five host syncs per minibatch, GradScaler always in."""
    c = trainer.config
    ent_coef, lr_factor = trainer._coefficients()
    for opt, lr in ((trainer.actor_opt, c.actor_lr), (trainer.critic_opt, c.critic_lr)):
        for group in opt.param_groups:
            group["lr"] = lr * lr_factor
    sums = {M.KL: 0.0, M.ENTROPY: 0.0, M.CRITIC_LOSS: 0.0, M.POLICY_LOSS: 0.0, M.CLIP_FRACTION: 0.0}
    steps = 0

    def step(net: torch.nn.Module, opt: torch.optim.Optimizer, scaler: torch.amp.GradScaler,
             loss: torch.Tensor, max_norm: float) -> None:
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        if max_norm > 0:
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(net.parameters(), max_norm)
        scaler.step(opt)
        scaler.update()

    for _ in range(c.update_epochs):
        order = trainer.rng_update.permutation(indices)
        for start in range(0, len(order), c.minibatch_size):
            mb = torch.as_tensor(order[start:start + c.minibatch_size])
            obs, adv = batch.obs[mb], batch.advantages[mb]
            out = trainer.actor.evaluate(obs, batch.actions[mb])
            log_ratio = out.log_prob.float() - batch.old_log_prob[mb]
            ratio = log_ratio.exp()
            surrogate = torch.min(ratio * adv, ratio.clamp(1 - c.clip_coef, 1 + c.clip_coef) * adv)
            policy_loss = -surrogate.mean()
            entropy = out.entropy.float().mean()
            step(trainer.actor, trainer.actor_opt, trainer.actor_scaler, policy_loss - ent_coef * entropy,
                 c.actor_max_grad_norm)
            critic_loss = ((trainer.critic(obs).float() - batch.returns[mb]) ** 2).mean()
            step(trainer.critic, trainer.critic_opt, trainer.critic_scaler, critic_loss,
                 c.critic_max_grad_norm)
            with torch.no_grad():
                sums[M.KL] += float(-log_ratio.mean())
                sums[M.ENTROPY] += float(entropy)
                sums[M.CRITIC_LOSS] += float(critic_loss)
                sums[M.POLICY_LOSS] += float(policy_loss)
                sums[M.CLIP_FRACTION] += float(((ratio - 1.0).abs() > c.clip_coef).float().mean())
            steps += 1
    return {k: v / steps for k, v in sums.items()}


def single_tensor_optimizers(trainer: PPOTrainer) -> None:
    """Replace the trainer's (still unused) optimizers by torch's CPU default, the per-parameter loop."""
    for name, net in (("actor_opt", trainer.actor), ("critic_opt", trainer.critic)):
        old = getattr(trainer, name)
        defaults = {k: v for k, v in old.defaults.items() if k in ("lr", "betas", "eps", "weight_decay")}
        setattr(trainer, name, type(old)(net.parameters(), foreach=False, **defaults))


CONFIGS = {
    "discrete subsample": dict(method="subsample", subsample_fraction=0.75, rollout_steps=700,
                               minibatch_size=64, update_epochs=2, seed=11),
    "continuous vanilla": paper_preset("Hopper-v5") | dict(rollout_steps=512, minibatch_size=64,
                                                          update_epochs=3, seed=12),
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
        assert fast.update(batches[0], indices[0]) == plain_update(plain, batches[1], indices[1])
        for a, b in ((fast.actor, plain.actor), (fast.critic, plain.critic)):
            for (key, x), y in zip(a.state_dict().items(), b.state_dict().values()):
                assert torch.equal(x, y), key
    fast.close()
    plain.close()
