"""Gradient diagnostics: the estimator on synthetic gradients with known answers (seeded simulations
that show its error rates), and the trainer's minibatch, block and per-transition gradients against
plain autograd (tests/test_mechanism_diagnostics.py: correlated gradients, the design effect, pooling)."""

import math

import numpy as np
import pytest
import torch

from trainables.ppo import metrics as M
from trainables.ppo.config import PPOConfig
from trainables.ppo.diagnostics import (block_bounds, block_noise_components, full_gradient, gradient_noise_stats,
                                        noise_components, per_transition_cosines)
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import Batch, PPOTrainer, clipped_surrogate


# ---------------------------------------------------------------- the estimator
def test_identical_gradients_give_cosines_of_one_and_no_noise() -> None:
    v = np.random.default_rng(0).standard_normal(50)
    sizes = np.array([10, 10, 10, 9, 9])
    out = gradient_noise_stats(np.tile(v, (5, 1)), sizes, np.tile(v, (5, 1)), sizes)
    assert out[M.GRAD_COSINE_SUCCESSIVE_BLOCKS] == pytest.approx(1.0, abs=1e-12)
    assert out[M.GRAD_COSINE_LEAVE_ONE_OUT] == pytest.approx(1.0, abs=1e-12)
    # G is derived from the minibatch gradients (sum_i b_i v / B): equal to v up to rounding, so ~0 noise.
    assert out[M.GRAD_NOISE_SCALE] == pytest.approx(0.0, abs=1e-12)
    assert out[M.GRAD_NOISE_SCALE_BLOCKS] == pytest.approx(0.0, abs=1e-12)


def test_successive_block_cosine_of_independent_gradients_is_zero_within_its_derived_spread() -> None:
    # For independent isotropic g_i in P dimensions, cos(g_i, g_{i+1}) has mean 0 and variance exactly
    # 1/P, and the n - 1 successive cosines are uncorrelated, so their mean has sd 1/sqrt(P (n - 1)).
    # Checked as a test of a 5% two-sided z-test: its rejection rate over 400 draws must be 5% within
    # 3 binomial sds (and the rate is printed by pytest -s for a look).
    P, n, draws = 200, 8, 400
    rng = np.random.default_rng(1)
    sd = 1.0 / math.sqrt(P * (n - 1))
    sizes = np.full(n, 32)
    cosines = []
    for _ in range(draws):
        g = rng.standard_normal((n, P))
        cosines.append(gradient_noise_stats(g, sizes, g, sizes)[M.GRAD_COSINE_SUCCESSIVE_BLOCKS])
    cosines = np.array(cosines)
    rate = np.mean(np.abs(cosines) > 1.96 * sd)
    print(f"independent gradients: mean cos {cosines.mean():+.4f}, sd {cosines.std():.4f} "
          f"(derived {sd:.4f}), 5% test rejects {rate:.3f}")
    assert abs(rate - 0.05) < 3 * math.sqrt(0.05 * 0.95 / draws)
    assert abs(cosines.mean()) < 4 * sd / math.sqrt(draws)
    assert cosines.std() == pytest.approx(sd, rel=0.15)  # sd of a sample sd of 400: ~3.5%


def synthetic_update(rng: np.random.Generator, mu: np.ndarray, sigma: np.ndarray, big: int,
                     n: int) -> tuple[np.ndarray, np.ndarray]:
    """B per-transition gradients mu + N(0, diag(sigma^2)), randomly partitioned into n minibatches as the
    trainer does (contiguous slices of a permutation, sizes differing by at most one): (g (n, P), sizes)."""
    x = mu + sigma * rng.standard_normal((big, mu.size))
    parts = np.array_split(rng.permutation(big), n)
    g = np.stack([x[part].mean(axis=0) for part in parts])
    sizes = np.array([len(part) for part in parts])
    # The size-weighted mean of the minibatch means is the mean over all B: what full_gradient relies on.
    np.testing.assert_allclose(full_gradient(g, sizes), x.mean(axis=0), rtol=1e-12, atol=1e-14)
    return g, sizes


def test_noise_components_are_unbiased_and_b_simple_is_right_within_its_sampling_error() -> None:
    rng = np.random.default_rng(2)
    P, big, n, reps = 100, 1400, 11, 300
    mu = rng.standard_normal(P)
    mu *= 1.0 / np.linalg.norm(mu)  # |G|^2 = 1
    sigma = rng.uniform(1.0, 2.0, P)
    trace, signal = float(np.sum(sigma ** 2)), 1.0
    truth = trace / signal
    est = np.array([[*noise_components(*synthetic_update(rng, mu, sigma, big, n)),
                     gradient_noise_stats(*synthetic_update(rng, mu, sigma, big, n))[M.GRAD_NOISE_SCALE]]
                    for _ in range(reps)])
    se = est.std(axis=0, ddof=1) / math.sqrt(reps)
    print(f"tr(Sigma) {trace:.1f}: {est[:, 0].mean():.1f} ± {se[0]:.1f}; |G|^2 1: {est[:, 1].mean():.4f} ± "
          f"{se[1]:.4f}; B_simple {truth:.1f}: {est[:, 2].mean():.1f} ± {se[2]:.1f}")
    assert abs(est[:, 0].mean() - trace) < 4 * se[0]
    assert abs(est[:, 1].mean() - signal) < 4 * se[1]
    # A ratio of unbiased estimates is biased by about truth x Var(signal estimate) / signal^2 (delta
    # method); allow that bias on top of 4 standard errors.
    bias = truth * est[:, 1].var(ddof=1) / signal ** 2
    assert abs(est[:, 2].mean() - truth) < 4 * se[2] + bias


def test_no_noise_scale_from_one_minibatch_or_without_signal() -> None:
    g = np.random.default_rng(3).standard_normal((1, 20))
    assert gradient_noise_stats(g, np.array([64])) == {}
    # Pure noise around G = 0 with B = 2n: the |G|^2 estimate is then about 0 and often negative; the
    # trace and the signal estimate are reported either way, the ratio only with a positive signal.
    rng = np.random.default_rng(4)
    outs = [gradient_noise_stats(*synthetic_update(rng, np.zeros(20), np.ones(20), 8, 4)) for _ in range(50)]
    assert any(M.GRAD_NOISE_SCALE not in out for out in outs)
    for out in outs:
        assert (M.GRAD_NOISE_SCALE in out) == (out[M.GRAD_NOISE_SIGNAL] > 0)
        if M.GRAD_NOISE_SCALE in out:
            assert out[M.GRAD_NOISE_SCALE] == pytest.approx(out[M.GRAD_NOISE_TRACE] / out[M.GRAD_NOISE_SIGNAL])


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match=r"expected minibatch_grads \(n, P\) with n >= 1 and sizes \(n,\); "
                                         r"got \(3, 4\), \(2,\)"):
        gradient_noise_stats(np.zeros((3, 4)), np.ones(2))
    with pytest.raises(ValueError, match=r"needs at least 2 minibatches, got 1"):
        noise_components(np.zeros((1, 4)), np.ones(1))
    with pytest.raises(ValueError, match=r"at least one transition; sizes=\[3.0, 0.0\]"):
        gradient_noise_stats(np.zeros((2, 4)), np.array([3, 0]))
    with pytest.raises(ValueError, match=r"needs at least 3 blocks, got 2"):
        block_noise_components(np.zeros((2, 4)), np.ones(2))


# ---------------------------------------------------------------- the trainer's gradients
def plain_policy_gradient(trainer: PPOTrainer, batch: Batch, rows: slice | np.ndarray) -> np.ndarray:
    """The policy-loss gradient of the actor on batch[rows] by one plain backward pass, flattened."""
    c = trainer.config
    out = trainer.actor.evaluate(batch.obs[rows], batch.actions[rows])
    ratio = (out.log_prob.float() - batch.old_log_prob[rows]).exp()
    loss = -clipped_surrogate(ratio, batch.advantages[rows], 1 - c.clip_coef, 1 + c.clip_coef).mean()
    grads = torch.autograd.grad(loss, list(trainer.actor.parameters()))
    return torch.cat([g.reshape(-1) for g in grads]).double().numpy()


CONFIGS = {
    "cartpole vanilla": dict(rollout_steps=700, minibatch_size=64, seed=3),  # a short last minibatch
    "cartpole steps_matched": dict(method="steps_matched", subsample_fraction=0.7, rollout_steps=700,
                                   minibatch_size=64, seed=3),
    "hopper subsample": paper_preset("Hopper-v5", 0.75) | dict(rollout_steps=512, minibatch_size=64, seed=3),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_minibatch_gradients_are_those_of_plain_backward_passes(name: str) -> None:
    trainer = PPOTrainer(PPOConfig(**CONFIGS[name]))
    rollout, _ = trainer.collect_rollout()
    batch, _ = trainer.prepare_batch(rollout)
    indices = trainer.update_indices(len(rollout.rewards))
    order = torch.as_tensor(np.random.default_rng(0).permutation(indices))
    epoch = Batch(*(t[order] for t in batch))
    bounds = trainer.minibatch_bounds(len(indices))
    fast = trainer.policy_gradients(epoch, bounds).double().numpy()
    plain = np.stack([plain_policy_gradient(trainer, epoch, slice(a, b)) for a, b in bounds])
    np.testing.assert_allclose(fast, plain, rtol=1e-5, atol=1e-7)
    # G as the size-weighted mean of the g_i is the gradient on all kept transitions.
    sizes = np.array([b - a for a, b in bounds])
    np.testing.assert_allclose(sizes @ fast / sizes.sum(), plain_policy_gradient(trainer, epoch, slice(None)),
                               rtol=1e-4, atol=1e-7)
    trainer.close()


def test_identical_transitions_in_the_trainer_give_cosines_of_one_and_no_noise() -> None:
    trainer = PPOTrainer(PPOConfig(rollout_steps=700, minibatch_size=64, seed=4))
    obs = torch.full((700, 4), 0.3)
    actions = torch.ones(700, dtype=torch.int64)
    with torch.no_grad():
        old = trainer.actor.evaluate(obs, actions).log_prob
    batch = Batch(obs, actions, old, torch.ones(700), torch.ones(700))
    out = trainer.gradient_diagnostics(batch, np.random.default_rng(0).permutation(700), trainer.minibatch_bounds(700))
    for name in (M.GRAD_COSINE_SUCCESSIVE_BLOCKS, M.GRAD_COSINE_LEAVE_ONE_OUT, *M.GRAD_COSINE_LAGS,
                 M.GRAD_COSINE_RANDOM_PAIRS):
        assert out[name] == pytest.approx(1.0, abs=1e-6), name
    assert 0.0 <= out[M.GRAD_NOISE_SCALE] < 1e-6 and 0.0 <= out[M.GRAD_NOISE_SCALE_BLOCKS] < 1e-6
    trainer.close()


def test_the_update_measures_its_first_epochs_transitions_at_the_pre_update_parameters() -> None:
    config = PPOConfig(method="subsample", subsample_fraction=0.75, rollout_steps=700, minibatch_size=64,
                       update_epochs=2, gradient_diagnostics=True, seed=5)
    trainer = PPOTrainer(config)
    rollout, _ = trainer.collect_rollout()
    batch, _ = trainer.prepare_batch(rollout)
    indices = trainer.update_indices(len(rollout.rewards))
    # The first epoch's order is the update's next permutation draw: replay it on a copy of the RNG.
    replay = np.random.default_rng()
    replay.bit_generator.state = trainer.rng_update.bit_generator.state
    order = replay.permutation(indices)
    bounds = trainer.minibatch_bounds(len(indices))
    g = np.stack([plain_policy_gradient(trainer, batch, order[a:b]) for a, b in bounds])
    sizes = np.array([b - a for a, b in bounds])
    times = np.sort(order)
    blocks = np.stack([plain_policy_gradient(trainer, batch, times[a:b]) for a, b in block_bounds(sizes)])
    singles = np.stack([plain_policy_gradient(trainer, batch, times[t:t + 1]) for t in range(len(times))])
    expected = gradient_noise_stats(g, sizes, blocks, sizes)
    expected.update(per_transition_cosines(singles, times, config.seed, trainer.env_steps))
    measured = trainer.update(batch, indices).metrics
    assert set(expected) == set(measured) & set(M.GRADIENT_DIAGNOSTICS)
    for name in expected:
        assert measured[name] == pytest.approx(expected[name], rel=1e-4, abs=1e-6), name
    trainer.close()


@pytest.mark.parametrize("params", [
    dict(method="steps_matched", subsample_fraction=0.75, total_steps=7000, eval_interval=2800),
    paper_preset("Hopper-v5") | dict(rollout_steps=1024, minibatch_size=128, update_epochs=2, total_steps=4096,
                                     eval_episodes=1),
], ids=["cartpole", "hopper"])
def test_an_end_to_end_run_reports_consistent_finite_diagnostics_and_changes_nothing_else(params: dict) -> None:
    rows = {}
    for on in (True, False):
        trainer = PPOTrainer(PPOConfig(**params | dict(gradient_diagnostics=on, seed=6)))
        rows[on] = [trainer.train_iteration() for _ in range(trainer.config.num_updates)]
        trainer.close()
    for with_diag, without in zip(rows[True], rows[False], strict=True):
        present = set(with_diag) & set(M.GRADIENT_DIAGNOSTICS)
        # With 8+ minibatches and 1024+ transitions every estimate but the two ratios is defined.
        assert present >= set(M.GRADIENT_DIAGNOSTICS) - {M.GRAD_NOISE_SCALE, M.GRAD_NOISE_SCALE_BLOCKS}
        assert all(math.isfinite(with_diag[name]) for name in present)
        for scale, trace, signal in ((M.GRAD_NOISE_SCALE, M.GRAD_NOISE_TRACE, M.GRAD_NOISE_SIGNAL),
                                     (M.GRAD_NOISE_SCALE_BLOCKS, M.GRAD_NOISE_TRACE_BLOCKS, M.GRAD_NOISE_SIGNAL_BLOCKS)):
            assert (scale in present) == (with_diag[signal] > 0)
            if scale in present:
                assert with_diag[scale] == pytest.approx(with_diag[trace] / with_diag[signal])
        cosines = [M.GRAD_COSINE_LEAVE_ONE_OUT, M.GRAD_COSINE_SUCCESSIVE_BLOCKS, *M.GRAD_COSINE_LAGS,
                   M.GRAD_COSINE_RANDOM_PAIRS]
        assert all(-1 <= with_diag[name] <= 1 for name in cosines)
        assert with_diag[M.GRAD_DESIGN_EFFECT] == pytest.approx(
            with_diag[M.GRAD_NOISE_TRACE_BLOCKS] / with_diag[M.GRAD_NOISE_TRACE])
        # The diagnostics draw no random numbers from the training streams and move no parameter: the
        # run is otherwise the same.
        rest = {k: v for k, v in with_diag.items() if k not in M.GRADIENT_DIAGNOSTICS and k != M.SPS}
        assert rest == {k: v for k, v in without.items() if k != M.SPS}


def test_diagnosing_every_kth_update_diagnoses_updates_1_k_plus_1_and_changes_nothing_else() -> None:
    """Both learners diagnose the same updates (1, 4, 7 with k = 3); the other updates log none, and the
    run, diagnostics included where logged, is the same as diagnosing every update."""
    from trainables.ppo.batched import SeedBatchTrainer

    params = dict(env_id="CartPole-v1", total_steps=8 * 256, rollout_steps=256, minibatch_size=64,
                  eval_interval=10**6, gradient_diagnostics=True, seed=3)
    rows = {}
    for every in (1, 3):
        trainer = PPOTrainer(PPOConfig(**params | dict(gradient_diagnostics_every=every)))
        rows[every] = [trainer.train_iteration() for _ in range(trainer.config.num_updates)]
        trainer.close()
    diagnosed = [i + 1 for i, row in enumerate(rows[3]) if M.GRAD_DESIGN_EFFECT in row]
    assert diagnosed == [1, 4, 7]
    for i, (every_1, every_3) in enumerate(zip(rows[1], rows[3], strict=True)):
        keep = set(every_3) - {M.SPS}
        assert {k: every_1[k] for k in keep} == {k: every_3[k] for k in keep}, i
        assert (set(every_1) - set(every_3)) <= set(M.GRADIENT_DIAGNOSTICS)
    batched = SeedBatchTrainer([PPOConfig(**params | dict(gradient_diagnostics_every=3))])
    batched_rows = [batched.train_iteration()[0] for _ in range(8)]
    batched.close()
    assert [i + 1 for i, row in enumerate(batched_rows) if M.GRAD_DESIGN_EFFECT in row] == [1, 4, 7]
