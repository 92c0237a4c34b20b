"""The stacked numpy networks' hand-written gradients, clipping and optimizers against torch autograd and
torch's optimizers, on random batches: both action types, several action dimensions, every loss term,
the ratio clip and the log-std clamp.

Gradients are compared in float64 (numpy and torch then agree to ~1e-12; a wrong term shows at O(1)),
the optimizers in float32 against torch's own float32 steps.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from trainables.ppo.networks import Critic, DiscreteActor, TanhGaussianActor, discrete_hidden
from trainables.ppo.stacked import (CategoricalHead, Layout, StackedAdam, TanhGaussianHead, clip_grad_norm,
                                    mlp_backward, mlp_forward, value_loss_grad)

S, B, OBS = 3, 37, 5
RTOL = 1e-9


def stacked_params(layout: Layout, nets: list[torch.nn.Sequential], extras: list[np.ndarray] | None = None,
                   dtype: type = np.float64) -> np.ndarray:
    """(S, P) parameters of S torch networks."""
    rows = [layout.from_torch(net, None if extras is None else extras[i]) for i, net in enumerate(nets)]
    flat = np.stack(rows).astype(dtype)
    # from_torch goes through float32; overwrite with the exact float64 values.
    for i, net in enumerate(nets):
        weights, biases, extra = layout.views(flat[i:i + 1])
        linears = [m for m in net if isinstance(m, torch.nn.Linear)]
        for m, w, b in zip(linears, weights, biases):
            w[0] = m.weight.detach().double().numpy().T
            b[0, 0] = m.bias.detach().double().numpy()
        if extra is not None and extras is not None:
            extra[0] = extras[i]
    return flat


def torch_flat_grad(params: list[torch.nn.Parameter], layout: Layout, log_std: torch.Tensor | None = None) -> np.ndarray:
    """The autograd gradient of one member in the layout's flat order."""
    linear_params = [p for p in params if p is not log_std]
    parts = []
    for weight, bias in zip(linear_params[0::2], linear_params[1::2]):
        parts += [weight.grad.double().numpy().T.ravel(), bias.grad.double().numpy().ravel()]
    if log_std is not None:
        parts.append(log_std.grad.double().numpy().ravel())
    return np.concatenate(parts)


def batch(rng: np.random.Generator, old_shift: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    obs = rng.normal(size=(S, B, OBS))
    adv = rng.normal(size=(S, B))
    adv[:, :3] = 0.0  # ties of the two surrogate branches outside the clip range
    return obs, adv


COEFS = np.array([[0.1], [0.2], [0.35]])  # per-member clip_coef
ENTS = np.array([[0.0], [0.01], [0.5]])  # per-member ent_coef


def torch_actor_loss(out: Any, old: np.ndarray, adv: np.ndarray, s: int) -> tuple[torch.Tensor, ...]:
    """Member ``s``'s clipped-surrogate loss in torch from its actor output, backpropagated as the learner's
    (policy loss - entropy coefficient x entropy); returns (log_ratio, ratio, clip range, policy_loss,
    entropy) for the comparisons."""
    log_ratio = out.log_prob - torch.as_tensor(old[s])
    ratio = log_ratio.exp()
    c = float(COEFS[s, 0])
    a = torch.as_tensor(adv[s])
    policy_loss = -torch.min(ratio * a, ratio.clamp(1 - c, 1 + c) * a).mean()
    entropy = out.entropy.mean()
    (policy_loss - float(ENTS[s, 0]) * entropy).backward()
    return log_ratio, ratio, c, policy_loss, entropy


@pytest.mark.parametrize("n_actions", [2, 3, 6])
def test_categorical_actor_gradient_matches_autograd(n_actions: int) -> None:
    rng = np.random.default_rng(n_actions)
    torch.manual_seed(n_actions)
    actors = [DiscreteActor(OBS, n_actions, 16).double() for _ in range(S)]
    layout = Layout([OBS, *discrete_hidden(16), n_actions])
    flat = stacked_params(layout, [a.net for a in actors])
    obs, adv = batch(rng)
    actions = rng.integers(n_actions, size=(S, B))
    weights, biases, _ = layout.views(flat)
    logits, cache = mlp_forward(weights, biases, obs, keep=True)
    # old log-probs shifted at random so that many ratios fall outside every member's clip range
    old = CategoricalHead.log_prob(logits, actions) + rng.normal(scale=0.4, size=(S, B))
    stats, d_logits = CategoricalHead.loss_grad(logits, actions, old, adv, COEFS, ENTS)
    grad = np.zeros_like(flat)
    gw, gb, _ = layout.views(grad)
    mlp_backward(weights, cache, d_logits, gw, gb)
    outside = 0
    for s, actor in enumerate(actors):
        out = actor.evaluate(torch.as_tensor(obs[s]), torch.as_tensor(actions[s]))
        log_ratio, ratio, c, policy_loss, entropy = torch_actor_loss(out, old, adv, s)
        outside += int(((ratio - 1).abs() > c).sum())
        np.testing.assert_allclose(stats.policy_loss[s], policy_loss.item(), rtol=RTOL)
        np.testing.assert_allclose(stats.entropy[s], entropy.item(), rtol=RTOL)
        np.testing.assert_allclose(stats.kl[s], -log_ratio.mean().item(), rtol=RTOL)
        np.testing.assert_allclose(stats.clip_fraction[s], ((ratio - 1).abs() > c).double().mean().item())
        np.testing.assert_allclose(grad[s], torch_flat_grad(list(actor.parameters()), layout), rtol=RTOL,
                                   atol=1e-12)
    assert outside > S * B // 4, "the batch must exercise the clipped branch"


@pytest.mark.parametrize("act_dim", [1, 3, 6])
def test_tanh_gaussian_actor_gradient_matches_autograd(act_dim: int) -> None:
    rng = np.random.default_rng(10 + act_dim)
    torch.manual_seed(act_dim)
    low, high = -np.linspace(0.5, 2.0, act_dim), np.linspace(1.0, 3.0, act_dim)
    actors = [TanhGaussianActor(OBS, act_dim, 16, low, high).double() for _ in range(S)]
    # log-std inside, on and outside the clamp [-2, 2]: the clamp's gradient is 0 outside only
    log_stds = [rng.uniform(-1.0, 0.5, size=act_dim) for _ in range(S)]
    log_stds[1][0] = 2.5
    log_stds[2][-1] = -2.0
    for actor, ls in zip(actors, log_stds):
        actor.log_std.data = torch.as_tensor(ls)
    layout = Layout([OBS, 16, 16, 16, act_dim], extra=act_dim)
    flat = stacked_params(layout, [a.net for a in actors], log_stds)
    obs, adv = batch(rng)
    pre_tanh = rng.normal(scale=2.0, size=(S, B, act_dim))
    pre_tanh[:, :4] = rng.choice([-1.0, 1.0], size=(S, 4, act_dim)) * rng.uniform(5, 20, size=(S, 4, act_dim))
    weights, biases, log_std = layout.views(flat)
    means, cache = mlp_forward(weights, biases, obs, keep=True)
    squash = TanhGaussianHead.squash_term(pre_tanh)
    # the torch actor keeps this constant in a float32 buffer; use the same value
    lhrs = float(actors[0].log_half_range_sum)
    new = TanhGaussianHead.log_prob(means, log_std, pre_tanh, squash, lhrs)
    old = new + rng.normal(scale=0.4, size=(S, B))
    stats, d_means, d_log_std = TanhGaussianHead.loss_grad(means, log_std, pre_tanh, squash, lhrs, old, adv,
                                                           COEFS, ENTS)
    grad = np.zeros_like(flat)
    gw, gb, g_extra = layout.views(grad)
    mlp_backward(weights, cache, d_means, gw, gb)
    g_extra[:] = d_log_std
    for s, actor in enumerate(actors):
        out = actor.evaluate(torch.as_tensor(obs[s]), torch.as_tensor(pre_tanh[s]))
        np.testing.assert_allclose(new[s], out.log_prob.detach().numpy(), rtol=RTOL)
        assert np.isfinite(new[s]).all()
        log_ratio, _, _, policy_loss, entropy = torch_actor_loss(out, old, adv, s)
        np.testing.assert_allclose(stats.policy_loss[s], policy_loss.item(), rtol=RTOL)
        np.testing.assert_allclose(stats.entropy[s], entropy.item(), rtol=RTOL)
        np.testing.assert_allclose(stats.kl[s], -log_ratio.mean().item(), rtol=RTOL)
        np.testing.assert_allclose(grad[s], torch_flat_grad(list(actor.net.parameters()) + [actor.log_std],
                                                            layout, actor.log_std), rtol=RTOL, atol=1e-12)
    assert g_extra[1, 0] == 0.0 and g_extra[2, -1] != 0.0  # outside the clamp / on its bound


def test_critic_gradient_matches_autograd() -> None:
    rng = np.random.default_rng(3)
    torch.manual_seed(3)
    critics = [Critic(OBS, [16, 8]).double() for _ in range(S)]
    layout = Layout([OBS, 16, 8, 1])
    flat = stacked_params(layout, [c.net for c in critics])
    obs = rng.normal(size=(S, B, OBS))
    returns = rng.normal(size=(S, B))
    weights, biases, _ = layout.views(flat)
    out, cache = mlp_forward(weights, biases, obs, keep=True)
    loss, d_values = value_loss_grad(out[..., 0], returns)
    grad = np.zeros_like(flat)
    gw, gb, _ = layout.views(grad)
    mlp_backward(weights, cache, d_values[..., None], gw, gb)
    for s, critic in enumerate(critics):
        torch_loss = ((critic(torch.as_tensor(obs[s])) - torch.as_tensor(returns[s])) ** 2).mean()
        torch_loss.backward()
        np.testing.assert_allclose(loss[s], torch_loss.item(), rtol=RTOL)
        np.testing.assert_allclose(grad[s], torch_flat_grad(list(critic.parameters()), layout), rtol=RTOL,
                                   atol=1e-12)


def test_dead_relu_units_get_no_gradient() -> None:
    rng = np.random.default_rng(4)
    layout = Layout([OBS, 8, 1])
    flat = rng.normal(size=(1, layout.size))
    weights, biases, _ = layout.views(flat)
    biases[0][0, 0, :4] = -100.0  # four hidden units that never fire
    out, cache = mlp_forward(weights, biases, rng.normal(size=(1, B, OBS)), keep=True)
    grad = np.zeros_like(flat)
    gw, gb, _ = layout.views(grad)
    mlp_backward(weights, cache, np.ones_like(out), gw, gb)
    assert (gw[0][0, :, :4] == 0).all() and (gb[0][0, 0, :4] == 0).all()
    assert (gw[0][0, :, 4:] != 0).any()


@pytest.mark.parametrize("max_norm", [0.0, 0.05, 1.0, 1e9])
def test_clip_grad_norm_matches_torch(max_norm: float) -> None:
    rng = np.random.default_rng(5)
    grads = rng.normal(size=(S, 40)).astype(np.float32)
    ours = grads.copy()
    norms = clip_grad_norm(ours, np.full(S, max_norm))
    for s in range(S):
        parts = [torch.tensor(grads[s, :25].reshape(5, 5)), torch.tensor(grads[s, 25:])]
        params = [torch.nn.Parameter(torch.zeros_like(p)) for p in parts]
        for p, g in zip(params, parts):
            p.grad = g.clone()
        if max_norm > 0:
            total = torch.nn.utils.clip_grad_norm_(params, max_norm)
            np.testing.assert_allclose(norms[s], float(total), rtol=1e-6)
        expected = np.concatenate([p.grad.numpy().ravel() for p in params])
        np.testing.assert_allclose(ours[s], expected, rtol=2e-7, atol=0)


def test_clip_grad_norm_is_per_member() -> None:
    grads = np.array([[3.0, 4.0], [30.0, 40.0], [0.3, 0.4]], dtype=np.float32)
    norms = clip_grad_norm(grads, np.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(norms, [5.0, 50.0, 0.5], rtol=1e-6)
    np.testing.assert_allclose(grads, [[0.6, 0.8], [0.6, 0.8], [0.3, 0.4]], rtol=1e-5)


@pytest.mark.parametrize("name", ["adam", "adamw"])
def test_stacked_adam_matches_torch_over_many_steps(name: str) -> None:
    rng = np.random.default_rng(6)
    lrs = np.array([3e-4, 1e-2, 0.1])
    params = rng.normal(size=(S, 30)).astype(np.float32)
    opt = StackedAdam(S, 30, weight_decay=0.01 if name == "adamw" else 0.0)
    torch_params = [torch.nn.Parameter(torch.tensor(params[s])) for s in range(S)]
    cls = torch.optim.AdamW if name == "adamw" else torch.optim.Adam
    torch_opts = [cls([p], lr=float(lr), foreach=True) for p, lr in zip(torch_params, lrs)]
    ours = params.copy()
    for _ in range(50):
        grads = rng.normal(size=(S, 30)).astype(np.float32)
        for s in range(S):
            torch_params[s].grad = torch.tensor(grads[s])
            torch_opts[s].step()
        opt.step(ours, grads.copy(), lrs)
    expected = np.stack([p.detach().numpy() for p in torch_params])
    # torch fuses its lerp into one FMA; after 50 steps the two agree to a few float32 ulps.
    np.testing.assert_allclose(ours, expected, rtol=1e-5, atol=1e-6)
    assert not np.allclose(ours, params, atol=1e-4)


def test_stacked_adam_steps_a_subset_of_members() -> None:
    rng = np.random.default_rng(7)
    params = rng.normal(size=(S, 10)).astype(np.float32)
    grads = rng.normal(size=(S, 10)).astype(np.float32)
    full, part = StackedAdam(S, 10, 0.01), StackedAdam(S, 10, 0.01)
    a = params.copy()
    full.step(a, grads.copy(), np.full(S, 1e-3))
    rows = np.array([0, 2])
    b = params.copy()
    sub = b[rows]
    part.step(sub, grads[rows].copy(), np.full(2, 1e-3), rows=rows)
    b[rows] = sub
    np.testing.assert_array_equal(b[rows], a[rows])
    np.testing.assert_array_equal(b[1], params[1])
    assert list(part.steps) == [1, 0, 1]
