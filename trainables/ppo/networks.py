"""Actor and critic networks as in the author's notebooks (docs/method.md), plus a numpy mirror for acting.

- Actor and critic are separate networks (separate optimizers in the trainer), default PyTorch init.
- Discrete: Linear(obs, d/2)-ReLU-Linear(d/2, d)-ReLU-Linear(d, d/2)-ReLU-Linear(d/2, out) for both;
  d_model=128 is the author's 64-128-64 (17,026 actor parameters on CartPole-v1, as the paper's table).
- Continuous actor: three hidden ReLU layers of d_model, a mean head and a state-independent log-std
  (initialised at -0.5, clamped to [-2, 2]); actions are tanh(u), u ~ N(mean, std), rescaled to the action
  bounds, with the tanh log-det correction. Continuous critic: two hidden ReLU layers of d_model.

Acting needs only an action per step, so it runs on a numpy copy of the actor (:class:`NumpyActor`), about
5x cheaper per step than a torch forward; log-probs and values of the whole rollout are then computed in
one batched torch pass, which is exact because the policy does not change during a rollout.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from trainables.ppo.config import LOG_STD_RANGE

LOG_STD_MIN, LOG_STD_MAX = LOG_STD_RANGE  # one definition: the config checks log_std_init against it
_LOG2 = math.log(2.0)


def mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers of the given sizes with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def relu_layers(x: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """``x`` through hidden layers given as (weight, bias, output buffer): each buffer gets
    max(x @ w + b, 0), computed in place; returns the last buffer. The acting fast paths share it."""
    matmul, add, maximum = np.matmul, np.add, np.maximum
    for w, b, h in layers:
        matmul(x, w, out=h)
        add(h, b, out=h)
        maximum(h, 0.0, out=h)
        x = h
    return x


def discrete_hidden(d_model: int) -> list[int]:
    """Hidden widths of the discrete networks: d/2, d, d/2."""
    return [max(1, d_model // 2), d_model, max(1, d_model // 2)]


class PolicyOutput(NamedTuple):
    """Batched log-probs and entropies, each of shape (B,)."""

    log_prob: torch.Tensor
    entropy: torch.Tensor


class DiscreteActor(nn.Module):
    """Categorical policy over ``n_actions`` logits."""

    def __init__(self, obs_dim: int, n_actions: int, d_model: int) -> None:
        super().__init__()
        self.net = mlp([obs_dim, *discrete_hidden(d_model), n_actions])

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor) -> PolicyOutput:
        """obs (B, obs_dim), actions (B,) int64 -> log-prob and entropy, each (B,)."""
        logits = self.net(obs)
        log_probs = torch.log_softmax(logits, dim=-1)
        log_prob = log_probs.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
        entropy = -(log_probs.exp() * log_probs).sum(-1)
        return PolicyOutput(log_prob, entropy)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> PolicyOutput:
        """:meth:`evaluate` (``torch.func.functional_call`` calls ``forward``)."""
        return self.evaluate(obs, actions)


def log1m_tanh_sq(u: torch.Tensor) -> torch.Tensor:
    """log(1 - tanh(u)^2), computed stably as 2 * (log 2 - u - softplus(-2u))."""
    return 2.0 * (_LOG2 - u - nn.functional.softplus(-2.0 * u))


class TanhGaussianActor(nn.Module):
    """tanh-squashed Gaussian with state-independent log-std, rescaled to [low, high].

    The stored action is the pre-tanh sample u (shape (B, act_dim)); the environment gets
    ``low + (tanh(u) + 1) * (high - low) / 2``. The log-density is that of the action the
    environment receives: log N(u) - sum log(1 - tanh(u)^2) - sum log((high - low) / 2).
    """

    def __init__(self, obs_dim: int, act_dim: int, d_model: int, low: np.ndarray,
                 high: np.ndarray, log_std_init: float = -0.5) -> None:
        super().__init__()
        self.net = mlp([obs_dim, d_model, d_model, d_model, act_dim])
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std_init)))
        half_range = (np.asarray(high, dtype=np.float64) - np.asarray(low, dtype=np.float64)) / 2.0
        self.register_buffer("log_half_range_sum", torch.tensor(float(np.log(half_range).sum())))

    def clamped_log_std(self) -> torch.Tensor:
        """log-std clamped to [-2, 2], shape (act_dim,)."""
        return self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def evaluate(self, obs: torch.Tensor, pre_tanh: torch.Tensor) -> PolicyOutput:
        """obs (B, obs_dim), pre_tanh (B, act_dim) -> log-prob of the rescaled action and entropy, (B,).

        The entropy is that of the Gaussian before the tanh, summed over action dimensions; with a
        state-independent std it is the same for every state and cannot see tanh saturation. The
        entropy of the squashed policy has no closed form: -E[log_prob] is its Monte-Carlo estimate
        (the trainer's ``entropy_squashed``).
        """
        mean = self.net(obs)
        log_std = self.clamped_log_std()
        # No argument validation: it checks every sample's support and scale on every minibatch (a host
        # sync each); the computed log-prob and entropy are the same.
        dist = torch.distributions.Normal(mean, log_std.exp(), validate_args=False)
        log_prob = dist.log_prob(pre_tanh).sum(-1) - log1m_tanh_sq(pre_tanh).sum(-1)
        log_prob = log_prob - self.log_half_range_sum
        entropy = dist.entropy().sum(-1)
        return PolicyOutput(log_prob, entropy)

    def forward(self, obs: torch.Tensor, pre_tanh: torch.Tensor) -> PolicyOutput:
        """:meth:`evaluate` (``torch.func.functional_call`` calls ``forward``)."""
        return self.evaluate(obs, pre_tanh)


class Critic(nn.Module):
    """State-value network; ``forward`` maps obs (B, obs_dim) to values (B,)."""

    def __init__(self, obs_dim: int, hidden: list[int]) -> None:
        super().__init__()
        self.net = mlp([obs_dim, *hidden, 1])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


class NumpyMLP:
    """A float32 numpy copy of an ``mlp`` (ReLU between layers); forward of one obs (obs_dim,).

    The hidden layers write into scratch arrays allocated once (no allocation per step); the output
    layer returns a new array, so callers may keep or modify it. The arithmetic is that of the plain
    loop ``x = relu(x @ w + b)`` (:meth:`forward_plain`), operation for operation.
    """

    def __init__(self, net: nn.Sequential) -> None:
        linears = [m for m in net if isinstance(m, nn.Linear)]
        self.weights = [np.ascontiguousarray(m.weight.detach().cpu().numpy().T, dtype=np.float32)
                        for m in linears]
        self.biases = [m.bias.detach().cpu().numpy().astype(np.float32) for m in linears]
        self._hidden = [(w, b, np.empty(w.shape[1], dtype=np.float32))
                        for w, b in zip(self.weights[:-1], self.biases[:-1])]
        self._out_w, self._out_b = self.weights[-1], self.biases[-1]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if x.ndim != 1:
            return self.forward_plain(x)
        return relu_layers(x, self._hidden) @ self._out_w + self._out_b

    def forward_plain(self, x: np.ndarray) -> np.ndarray:
        """The reference forward, allocating every layer's output; x (obs_dim,) or (B, obs_dim)."""
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = x @ w + b
            if i < last:
                np.maximum(x, 0.0, out=x)
        return x


class NumpyActor:
    """Per-step action selection on a numpy snapshot of the actor (no autograd, no torch dispatch).

    Discrete: inverse-CDF sampling of softmax(logits) with one uniform draw. Continuous: u = mean +
    std * N(0, 1) draw, returned as the stored pre-tanh action. Rebuild it after every update.
    """

    def __init__(self, actor: nn.Module, low: np.ndarray | None = None,
                 high: np.ndarray | None = None) -> None:
        self.mlp = NumpyMLP(actor.net)
        self.continuous = isinstance(actor, TanhGaussianActor)
        self._last_action = self.mlp.weights[-1].shape[1] - 1
        if self.continuous:
            assert low is not None and high is not None
            self.std = actor.clamped_log_std().detach().cpu().exp().numpy().astype(np.float32)
            self.low = np.asarray(low, dtype=np.float64)
            self.half_range = (np.asarray(high, dtype=np.float64) - self.low) / 2.0

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray | int:
        """One stochastic action: an int (discrete) or the pre-tanh sample u (act_dim,) float32."""
        out = self.mlp(obs)  # a new array, safe to modify in place
        if self.continuous:
            # mean + std * float32(N(0, 1) draw in float64); the cast happens inside the multiply.
            out += np.multiply(self.std, rng.standard_normal(out.shape[0]), dtype=np.float32)
            return out
        out -= np.maximum.reduce(out)
        np.exp(out, out=out)
        cdf = out.cumsum()
        index = int(cdf.searchsorted(rng.random() * cdf[-1], side="right"))
        return index if index < self._last_action else self._last_action

    def deterministic(self, obs: np.ndarray) -> np.ndarray | int:
        """Evaluation action: argmax (discrete) or the mean as pre-tanh u (continuous)."""
        out = self.mlp(obs)
        return out if self.continuous else int(out.argmax())

    def to_env(self, action: np.ndarray | int) -> np.ndarray | int:
        """The environment's action: tanh(u) rescaled to the bounds (continuous), unchanged otherwise.

        Computes low + (tanh(u) + 1) * half_range in float64, in place on the tanh output.
        """
        if self.continuous:
            env_action = np.tanh(action, dtype=np.float64)
            env_action += 1.0
            env_action *= self.half_range
            env_action += self.low
            return env_action
        return action


def make_networks(obs_dim: int, act_dim: int, d_model: int, low: np.ndarray | None = None,
                  high: np.ndarray | None = None, log_std_init: float = 0.0) -> tuple[nn.Module, nn.Module]:
    """(actor, critic) of the presets' shapes, built in this order (the torch RNG draws their initial
    weights in it): with action bounds ``low``/``high`` a TanhGaussianActor and a critic of two ``d_model``
    layers; without, a DiscreteActor of ``act_dim`` actions and a critic of :func:`discrete_hidden` layers."""
    if low is not None:
        assert high is not None
        actor: nn.Module = TanhGaussianActor(obs_dim, act_dim, d_model, low, high, log_std_init)
        return actor, Critic(obs_dim, [d_model, d_model])
    return DiscreteActor(obs_dim, act_dim, d_model), Critic(obs_dim, discrete_hidden(d_model))
