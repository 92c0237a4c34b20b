"""The tanh-squashed Gaussian: its log-prob is the density of the rescaled action (change of variables),
right in several action dimensions and far into saturation; its Gaussian entropy is the closed form; the
squashed entropy (-E[log-prob]) sees the saturation that the Gaussian entropy cannot."""

import math

import numpy as np
import pytest
import scipy.stats
import torch

from trainables.ppo.networks import TanhGaussianActor, log1m_tanh_sq


def make_actor(low, high, act_dim: int = 1, mean: float | None = None, log_std: float = -0.5) -> TanhGaussianActor:
    """An actor with bounds [low, high]; with ``mean``, its mean head outputs that constant everywhere."""
    torch.manual_seed(0)
    actor = TanhGaussianActor(obs_dim=3, act_dim=act_dim, d_model=8, low=np.broadcast_to(low, act_dim),
                              high=np.broadcast_to(high, act_dim), log_std_init=log_std)
    if mean is not None:
        with torch.no_grad():
            actor.net[-1].weight.zero_()
            actor.net[-1].bias.fill_(mean)
    return actor


def action_of(u: np.ndarray, low: float, high: float) -> np.ndarray:
    return low + (np.tanh(u) + 1.0) * (high - low) / 2.0


def log_sech2(u: np.ndarray) -> np.ndarray:
    """log(1 - tanh(u)^2) = log(sech(u)^2) = 2 (log 2 - logaddexp(u, -u)), in float64 (an independent form
    of networks.log1m_tanh_sq, which uses softplus)."""
    return 2.0 * (np.log(2.0) - np.logaddexp(u, -u))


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


@pytest.mark.parametrize("act_dim", [1, 3, 6])
def test_log_prob_and_entropy_in_several_dimensions_and_far_into_saturation(act_dim: int) -> None:
    rng = np.random.default_rng(act_dim)
    low = -rng.uniform(0.5, 3.0, act_dim)
    high = rng.uniform(0.5, 3.0, act_dim)
    actor = make_actor(low, high, act_dim)
    with torch.no_grad():
        actor.log_std.copy_(torch.as_tensor(rng.uniform(-1.5, 1.5, act_dim), dtype=torch.float32))
    obs = torch.as_tensor(rng.standard_normal((64, 3)), dtype=torch.float32)
    # Half ordinary values, half |u| in [5, 20], where float32 tanh(u) is +-1 and log(1 - tanh^2) would be -inf.
    u = rng.standard_normal((64, act_dim))
    u[32:] = rng.choice([-1.0, 1.0], (32, act_dim)) * rng.uniform(5.0, 20.0, (32, act_dim))
    u32 = torch.as_tensor(u, dtype=torch.float32)
    with torch.no_grad():
        out = actor.evaluate(obs, u32)
        mean = actor.net(obs).double().numpy()
        std = actor.clamped_log_std().exp().double().numpy()
    u64 = u32.double().numpy()  # the float32 values the actor saw
    expected = (scipy.stats.norm.logpdf(u64, mean, std) - log_sech2(u64) - np.log((high - low) / 2)).sum(-1)
    log_prob = out.log_prob.double().numpy()
    assert np.isfinite(log_prob).all()
    np.testing.assert_allclose(log_prob, expected, rtol=1e-5, atol=1e-3)
    # Gaussian entropy: sum over dimensions of 0.5 log(2 pi e) + log sigma, the same for every state.
    gaussian = float(np.sum(0.5 * np.log(2 * np.pi * np.e) + np.log(std)))
    np.testing.assert_allclose(out.entropy.double().numpy(), gaussian, rtol=1e-6)


def test_log1m_tanh_sq_is_finite_and_right_far_out() -> None:
    u = np.array([-20.0, -12.0, -5.0, 0.0, 5.0, 12.0, 20.0])
    got = log1m_tanh_sq(torch.tensor(u, dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(got, log_sech2(u), rtol=1e-6)
    naive = torch.log(1 - torch.tanh(torch.tensor([12.0, 20.0])) ** 2)
    assert torch.isinf(naive).all()  # why the stable form is needed


def squashed_entropy_gap(mean: float, std: float) -> float:
    """E[log(1 - tanh(u)^2)], u ~ N(mean, std^2), by quadrature: what the tanh adds to the entropy of an
    action in [-1, 1] (negative: squashing only compresses)."""
    u = np.linspace(mean - 12 * std, mean + 12 * std, 200_001)
    return float(np.trapezoid(scipy.stats.norm.pdf(u, mean, std) * log_sech2(u), u))


@pytest.mark.parametrize(("mean", "std", "act_dim", "gap_per_dim"), [
    (0.0, math.exp(-0.5), 1, -0.32),  # the author's initial std: about -0.32 nats per dimension at mean 0
    (0.0, math.exp(-0.5), 3, -0.32),
    (3.0, math.exp(-0.5), 1, -4.62),  # pushed into saturation
    (5.0, math.exp(1.0), 6, None),  # wide and far out
])
def test_squashed_entropy_sees_saturation_the_gaussian_entropy_cannot(mean: float, std: float, act_dim: int,
                                                                       gap_per_dim: float | None) -> None:
    actor = make_actor(-1.0, 1.0, act_dim, mean=mean, log_std=math.log(std))
    n = 200_000
    obs = torch.zeros(n, 3)
    u = torch.as_tensor(mean + std * np.random.default_rng(0).standard_normal((n, act_dim)), dtype=torch.float32)
    with torch.no_grad():
        out = actor.evaluate(obs, u)
    log_prob = out.log_prob.double().numpy()
    squashed = -log_prob.mean()  # the trainer's entropy_squashed: -mean log pi of the acting samples
    gaussian = float(out.entropy[0])
    gap = act_dim * squashed_entropy_gap(mean, std)
    if gap_per_dim is not None:
        assert gap / act_dim == pytest.approx(gap_per_dim, abs=0.005)
    # The Monte-Carlo estimate agrees with quadrature within 4 of its standard errors.
    assert abs((squashed - gaussian) - gap) < 4 * log_prob.std() / math.sqrt(n)
    assert squashed < gaussian
