"""The row of docs/metrics.md: exactly what an update measured, and each always-on metric's value."""

import math

import numpy as np
import pytest
import scipy.stats
import torch

from trainables.ppo import metrics as M
from trainables.ppo.config import PPOConfig
from trainables.ppo.gae import compute_gae
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import PPOTrainer


# ---------------------------------------------------------------- pre-update rollout metrics by hand
def test_rollout_metrics_against_hand_computation() -> None:
    returns = np.array([1.0, 2.0, 3.0, 4.0])
    values = np.array([0.5, 2.5, 2.0, 4.0])
    # R - V = [0.5, -0.5, 1, 0]: mean 0.25, Var = (0.0625 + 0.5625 + 0.5625 + 0.0625) / 4 = 0.3125;
    # Var(R) = 1.25, so EV = 1 - 0.3125 / 1.25 = 0.75; mean(R) = 2.5.
    out = M.rollout_metrics(returns, values)
    assert out == {M.VALUE_BIAS: 0.25, M.RETURN_MEAN: 2.5, M.EXPLAINED_VARIANCE: pytest.approx(0.75, abs=1e-15)}
    # A critic that is right everywhere explains everything, one that is constant explains nothing.
    assert M.rollout_metrics(returns, returns)[M.EXPLAINED_VARIANCE] == 1.0
    assert M.rollout_metrics(returns, np.full(4, 2.5))[M.EXPLAINED_VARIANCE] == 0.0


@pytest.mark.parametrize(("returns", "present"), [
    ([99.0, 101.0], True),  # std 1 = 0.01 x mean(|R|) 100: at the threshold, kept
    ([99.001, 100.999], False),  # std 0.999 < 1
    ([-99.0, -101.0], True),  # mean(abs(R)), so negative returns are judged alike
    ([100.0, 100.0], False),  # Var(R) = 0
    ([0.0, 0.0], False),  # Var(R) = 0 and mean(abs(R)) = 0: undefined, left out
    ([-1.0, 1.0], True),  # mean(R) = 0 but mean(abs(R)) = 1
])
def test_explained_variance_is_left_out_on_degenerate_returns(returns: list[float], present: bool) -> None:
    out = M.rollout_metrics(np.array(returns), np.zeros(2))
    assert (M.EXPLAINED_VARIANCE in out) is present
    assert out[M.RETURN_MEAN] == out[M.VALUE_BIAS] == np.mean(returns)


def test_explained_variance_absent_in_a_real_degenerate_run_and_present_otherwise() -> None:
    # gamma = 0 on CartPole: every lambda-return is the step's reward, 1 (to round-off): degenerate.
    degenerate = PPOTrainer(PPOConfig(gamma=0.0, total_steps=4200, seed=1))
    normal = PPOTrainer(PPOConfig(total_steps=4200, seed=1))
    for _ in range(3):
        assert M.EXPLAINED_VARIANCE not in degenerate.train_iteration()
        assert math.isfinite(normal.train_iteration()[M.EXPLAINED_VARIANCE])
    degenerate.close()
    normal.close()


def test_prepare_batch_statistics_match_an_independent_gae() -> None:
    trainer = PPOTrainer(PPOConfig(rollout_steps=600, minibatch_size=60, seed=5))
    rollout, _ = trainer.collect_rollout()
    batch, stats = trainer.prepare_batch(rollout)
    with torch.no_grad():
        values = trainer.critic(torch.as_tensor(rollout.obs)).double().numpy()
        next_values = trainer.critic(torch.as_tensor(rollout.next_obs)).double().numpy()
    gae = compute_gae(rollout.rewards, values, next_values, rollout.terminated, rollout.episode_end, 0.99, 0.98)
    assert stats[M.RETURN_MEAN] == pytest.approx(gae.returns.mean(), rel=1e-12)
    assert stats[M.VALUE_BIAS] == pytest.approx((gae.returns - values).mean(), rel=1e-12)
    assert stats[M.EXPLAINED_VARIANCE] == pytest.approx(
        1 - np.var(gae.returns - values) / np.var(gae.returns), rel=1e-12)
    assert M.ENTROPY_SQUASHED not in stats  # discrete: the update's entropy is the squashed one
    trainer.close()


# ---------------------------------------------------------------- which metrics a row holds
def test_rows_hold_exactly_what_each_update_measured() -> None:
    # MountainCar's random-policy episodes last 200 steps (truncation): with 50-step rollouts an episode
    # ends only in updates 4 and 8. Evaluation: the first update, crossings of 120, 240, 360, 480, the last.
    trainer = PPOTrainer(PPOConfig(env_id="MountainCar-v0", rollout_steps=50, minibatch_size=25,
                                   total_steps=500, eval_interval=120, eval_episodes=1, seed=0))
    rows = [trainer.train_iteration() for _ in range(10)]
    assert trainer.done and trainer.divergence is None
    has = lambda name: [i + 1 for i, row in enumerate(rows) if name in row]  # noqa: E731
    assert has(M.EVAL_RETURN) == [1, 3, 5, 8, 10]
    assert has(M.TRAIN_RETURN) == [4, 8] and rows[3][M.TRAIN_RETURN] == rows[7][M.TRAIN_RETURN] == -200.0
    assert trainer.last_eval_return == rows[-1][M.EVAL_RETURN]
    for row in rows:
        assert set(M.ALWAYS_PRESENT) <= set(row)
        assert not set(M.GRADIENT_DIAGNOSTICS) & set(row)
        assert tuple(row) == tuple(m for m in M.METRIC_NAMES if m in row)
    assert [row[M.ENV_STEPS] for row in rows] == [50.0 * (i + 1) for i in range(10)]
    trainer.close()


def test_ordered_row_refuses_a_name_that_is_no_metric() -> None:
    with pytest.raises(ValueError, match="not metric names: kl_afterr; the names are env_steps, "):
        M.ordered_row({M.KL: 0.1, "kl_afterr": 0.2})


# ---------------------------------------------------------------- kl_after
def test_kl_after_is_zero_when_nothing_moves_and_positive_otherwise() -> None:
    trainer = PPOTrainer(PPOConfig(rollout_steps=700, minibatch_size=70, seed=2))
    rollout, _ = trainer.collect_rollout()
    batch, _ = trainer.prepare_batch(rollout)
    # PPOConfig refuses lr = 0, so this instance's update runs with a learning-rate factor of 0: every
    # optimizer step is then a no-op (Adam moves by lr x m / sqrt(v); AdamW decays by 1 - lr x wd).
    coefficients = trainer._coefficients
    trainer._coefficients = lambda: (coefficients()[0], 0.0)
    before = [p.detach().clone() for p in trainer.actor.parameters()]
    result = trainer.update(batch, trainer.update_indices(len(rollout.rewards)))
    assert [group["lr"] for group in trainer.actor_opt.param_groups] == [0.0]
    assert all(torch.equal(a, b) for a, b in zip(before, trainer.actor.parameters()))
    assert result.metrics[M.KL_AFTER] == 0.0
    assert result.metrics[M.KL] == 0.0  # k1 before every step at unchanged parameters: 0 too
    trainer._coefficients = coefficients
    moved = trainer.update(batch, trainer.update_indices(len(rollout.rewards)))
    assert moved.metrics[M.KL_AFTER] > 0
    trainer.close()


@pytest.mark.parametrize("params", [
    dict(method="subsample", subsample_fraction=0.75, total_steps=14_000, seed=4),
    paper_preset("Hopper-v5", 0.75) | dict(rollout_steps=512, minibatch_size=64, total_steps=4096, seed=4,
                                           eval_episodes=1),
], ids=["cartpole", "hopper"])
def test_kl_after_is_never_negative_and_positive_when_the_policy_moves(params: dict) -> None:
    trainer = PPOTrainer(PPOConfig(**params))
    rows = [trainer.train_iteration() for _ in range(trainer.config.num_updates)]
    kl_after = np.array([row[M.KL_AFTER] for row in rows])
    assert (kl_after > 0).all()
    # The in-update k1 estimator can be negative on a minibatch; k3 over the rollout never is.
    assert np.isfinite([row[M.KL] for row in rows]).all()
    trainer.close()


# ---------------------------------------------------------------- entropy_squashed
def test_entropy_squashed_is_minus_the_mean_log_density_of_the_env_actions() -> None:
    # Pendulum's bounds are [-2, 2]: the density of a = 2 tanh(u) has the bounds' log-scale log 2 in it.
    trainer = PPOTrainer(PPOConfig(env_id="Pendulum-v1", rollout_steps=400, minibatch_size=50, seed=6))
    rollout, _ = trainer.collect_rollout()
    with torch.no_grad():
        mean = trainer.actor.net(torch.as_tensor(rollout.obs)).double().numpy()[:, 0]
        std = float(trainer.actor.clamped_log_std().exp())
    u = rollout.actions[:, 0].astype(np.float64)
    # Independent of networks.py: scipy's normal density and d(2 tanh u)/du = 2 / cosh(u)^2.
    log_density = scipy.stats.norm.logpdf(u, mean, std) - np.log(2.0 / np.cosh(u) ** 2)
    _, stats = trainer.prepare_batch(rollout)
    assert stats[M.ENTROPY_SQUASHED] == pytest.approx(-log_density.mean(), rel=1e-5)
    trainer.close()


def test_discrete_entropy_squashed_equals_entropy() -> None:
    trainer = PPOTrainer(PPOConfig(total_steps=2800, seed=7))
    for _ in range(2):
        row = trainer.train_iteration()
        assert row[M.ENTROPY_SQUASHED] == row[M.ENTROPY]
    trainer.close()


# ---------------------------------------------------------------- entropy coefficient and LR schedule
def test_entropy_coefficient_decays_linearly_in_env_steps() -> None:
    trainer = PPOTrainer(PPOConfig(ent_coef=1e-4, ent_coef_end=0.0, anneal_lr=True, total_steps=10_000,
                                   rollout_steps=1000, minibatch_size=100))
    # By hand: beta = 1e-4 + (0 - 1e-4) x min(1, steps / 10,000); the LR factor is 1 - that progress.
    for steps, beta, lr_factor in ((0, 1e-4, 1.0), (2500, 7.5e-5, 0.75), (10_000, 0.0, 0.0), (12_000, 0.0, 0.0)):
        trainer.env_steps = steps
        ent, factor = trainer._coefficients()
        assert ent == pytest.approx(beta, rel=1e-12, abs=1e-20) and factor == pytest.approx(lr_factor, abs=1e-15)
    constant = PPOTrainer(PPOConfig(ent_coef=0.01, total_steps=10_000, rollout_steps=1000, minibatch_size=100))
    constant.env_steps = 7000
    assert constant._coefficients() == (0.01, 1.0)
    trainer.close()
    constant.close()
