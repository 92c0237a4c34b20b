"""The tanh-squashed Gaussian's log-prob is the density of the rescaled action (change of variables)."""

import numpy as np
import torch

from trainables.ppo.networks import TanhGaussianActor


def make_actor(low: float, high: float) -> TanhGaussianActor:
    torch.manual_seed(0)
    return TanhGaussianActor(obs_dim=3, act_dim=1, d_model=8, low=np.array([low]), high=np.array([high]))


def action_of(u: np.ndarray, low: float, high: float) -> np.ndarray:
    return low + (np.tanh(u) + 1.0) * (high - low) / 2.0


def test_log_prob_matches_numerical_change_of_variables() -> None:
    low, high = -0.4, 2.0
    actor = make_actor(low, high)
    obs = torch.randn(1, 3)
    u = np.linspace(-3.0, 3.0, 41)
    with torch.no_grad():
        mean = float(actor.net(obs)[0, 0])
        std = float(actor.clamped_log_std().exp()[0])
        log_prob = actor.evaluate(obs.expand(len(u), 3), torch.tensor(u, dtype=torch.float32)[:, None]).log_prob.numpy()
    # p_a(a) = p_u(u) / |da/du|, with da/du by central differences.
    h = 1e-5
    dadu = (action_of(u + h, low, high) - action_of(u - h, low, high)) / (2 * h)
    log_normal = -0.5 * ((u - mean) / std) ** 2 - np.log(std * np.sqrt(2 * np.pi))
    np.testing.assert_allclose(log_prob, log_normal - np.log(dadu), rtol=1e-4, atol=1e-4)


def test_density_integrates_to_one_over_the_action_bounds() -> None:
    low, high = -1.0, 3.0
    actor = make_actor(low, high)
    obs = torch.randn(1, 3)
    u = np.linspace(-6.0, 6.0, 40001)
    with torch.no_grad():
        log_prob = actor.evaluate(obs.expand(len(u), 3), torch.tensor(u, dtype=torch.float32)[:, None]).log_prob.double().numpy()
    a = action_of(u, low, high)
    np.testing.assert_allclose(np.trapezoid(np.exp(log_prob), a), 1.0, atol=2e-3)
