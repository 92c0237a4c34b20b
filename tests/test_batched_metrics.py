"""SeedBatchTrainer's metrics against hand computations: the row contract of docs/metrics.md, kl_after,
entropy_squashed, return_mean, value_bias, explained_variance, the steps-matched minibatch split, the
gradient diagnostics and the entropy-coefficient decay.

The hand computations use the torch modules of ``trainables/ppo/networks.py`` loaded with the batch's
parameters, ``compute_gae`` and ``gradient_noise_stats``: an independent path to the same numbers, equal
to float32 rounding (rtol 1e-5 where one value is compared, 1e-4 where the numbers are differences of
near-equal log-probs).
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch

from trainables.ppo import metrics as M
from trainables.ppo.batched import SeedBatchTrainer
from trainables.ppo.config import PPOConfig, kept_count
from trainables.ppo.diagnostics import block_bounds, full_gradient, gradient_noise_stats, per_transition_cosines
from trainables.ppo.gae import compute_gae
from trainables.ppo.networks import make_networks
from trainables.ppo.presets import paper_preset

CARTPOLE = PPOConfig(rollout_steps=300, minibatch_size=64, update_epochs=2, total_steps=3000, eval_interval=600,
                     eval_episodes=2)
HOPPER = PPOConfig(**paper_preset("Hopper-v5") | dict(rollout_steps=256, minibatch_size=64, update_epochs=2,
                                                      total_steps=2048, eval_interval=512, eval_episodes=1))


def torch_nets(trainer: SeedBatchTrainer, slot: int) -> tuple[torch.nn.Module, torch.nn.Module]:
    """The torch actor and critic holding member ``slot``'s current parameters."""
    c = trainer.config
    actor, critic = make_networks(trainer.obs_dim, trainer.act_dim, c.d_model,
                                  trainer.low, trainer.high, c.log_std_init)
    for net, layout, flat in ((actor, trainer._actor_layout, trainer._actor_params[slot]),
                              (critic, trainer._critic_layout, trainer._critic_params[slot])):
        weights, biases, extra = layout.views(flat[None])
        linears = [m for m in net.net if isinstance(m, torch.nn.Linear)]
        with torch.no_grad():
            for m, w, b in zip(linears, weights, biases):
                m.weight.copy_(torch.as_tensor(w[0].T))
                m.bias.copy_(torch.as_tensor(b[0, 0]))
            if extra is not None:
                net.log_std.copy_(torch.as_tensor(extra[0]))
    return actor, critic


def log_probs(actor: torch.nn.Module, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return actor.evaluate(torch.as_tensor(obs), torch.as_tensor(actions)).log_prob.double().numpy()


# ---------------------------------------------------------------------------------------- row contract
def test_rows_hold_exactly_the_measured_metrics_in_contract_order() -> None:
    # Pendulum: 200-step episodes that only truncate; with 64-step rollouts the first episode ends in
    # update 4, so updates 1-3 measured no training return.
    config = PPOConfig(env_id="Pendulum-v1", rollout_steps=64, minibatch_size=32, total_steps=640, eval_interval=192,
                       eval_episodes=1, d_model=16, ent_coef=0.0)
    trainer = SeedBatchTrainer.from_seeds(config, [0, 1])
    history = []
    while not trainer.done:
        history.append(trainer.train_iteration())
    assert len(history) == 10
    for update, rows in enumerate(history, start=1):
        for row in rows:
            assert row is not None
            assert list(row) == [m for m in M.METRIC_NAMES if m in row]
            assert set(M.ALWAYS_PRESENT) <= set(row)
            assert not set(M.GRADIENT_DIAGNOSTICS) & set(row)
            assert (M.TRAIN_RETURN in row) == (update in (4, 7, 10))  # episodes end at 200, 400, 600
            # evaluations: after the first update, when env_steps cross a multiple of 192, after the last
            assert (M.EVAL_RETURN in row) == (update in (1, 3, 6, 9, 10))
            assert row[M.KEPT_TRANSITIONS] == 64 and row[M.ENV_STEPS] == 64 * update
            assert all(math.isfinite(v) for v in row.values())
    assert trainer.last_eval_return == [history[-1][i][M.EVAL_RETURN] for i in range(2)]


def test_explained_variance_is_left_out_on_degenerate_returns() -> None:
    stats = SeedBatchTrainer._rollout_stats
    values = np.linspace(0.0, 1.0, 50)
    spread = np.linspace(-5.0, 5.0, 50)
    assert M.EXPLAINED_VARIANCE in stats(spread, values, None)
    flat = np.full(50, 100.0) + np.linspace(-0.5, 0.5, 50)  # std 0.29 < 0.01 * 100
    row = stats(flat, values, None)
    assert M.EXPLAINED_VARIANCE not in row
    assert row[M.RETURN_MEAN] == pytest.approx(100.0) and row[M.VALUE_BIAS] == pytest.approx(99.5)
    assert M.EXPLAINED_VARIANCE not in stats(np.zeros(50), values, None)  # std 0: no ratio at all
    ev = stats(spread, 0.5 * spread, None)[M.EXPLAINED_VARIANCE]
    assert ev == pytest.approx(1.0 - np.var(0.5 * spread) / np.var(spread))


# ---------------------------------------------------------------------------------------- hand computations
PENDULUM = PPOConfig(env_id="Pendulum-v1", rollout_steps=256, minibatch_size=64, total_steps=2560,
                     eval_interval=512, eval_episodes=1, d_model=32)
"""200-step episodes that end by truncation only: the truncation bootstrap shows in every rollout."""


@pytest.mark.parametrize("config", [CARTPOLE, HOPPER, PENDULUM,
                                    dataclasses.replace(PENDULUM, truncation_bootstrap=False)],
                         ids=["discrete", "continuous", "truncations", "truncation as termination"])
def test_rollout_and_update_metrics_match_hand_computations(config: PPOConfig) -> None:
    trainer = SeedBatchTrainer.from_seeds(dataclasses.replace(config, gamma=0.97), [0, 5])
    trainer.train_iteration()  # start from trained parameters, not the initial ones
    rollouts, _ = trainer.collect_rollout()
    if config.env_id == "Pendulum-v1":
        assert rollouts.episode_end.any() and not rollouts.terminated.any()
    before = [torch_nets(trainer, slot) for slot in range(2)]
    batch, stats = trainer.prepare_batch(rollouts)
    indices = trainer.update_indices(rollouts.lengths)
    rows, _ = trainer.update(batch, indices, rollouts.lengths)
    for slot in range(2):
        actor, critic = before[slot]
        obs, actions = rollouts.obs[slot], rollouts.actions[slot]
        old = log_probs(actor, obs, actions)
        np.testing.assert_allclose(batch.old_log_prob[slot], old, rtol=1e-5, atol=1e-5)
        with torch.no_grad():
            values = critic(torch.as_tensor(obs)).double().numpy()
            next_values = critic(torch.as_tensor(rollouts.next_obs[slot])).double().numpy()
        # truncation_bootstrap False treats a time-limit end as a termination (no bootstrap)
        terminated = rollouts.terminated[slot] if config.truncation_bootstrap else rollouts.episode_end[slot]
        gae = compute_gae(rollouts.rewards[slot], values, next_values, terminated,
                          rollouts.episode_end[slot], 0.97, config.gae_lambda)
        residual = gae.returns - values
        assert stats[slot][M.RETURN_MEAN] == pytest.approx(gae.returns.mean(), rel=1e-5)
        assert stats[slot][M.VALUE_BIAS] == pytest.approx(residual.mean(), rel=1e-5, abs=1e-6)
        assert stats[slot][M.EXPLAINED_VARIANCE] == pytest.approx(1 - np.var(residual) / np.var(gae.returns),
                                                                  rel=1e-5, abs=1e-6)
        if trainer.continuous:
            # the density of the action the env received, tanh log-det and bounds included
            assert stats[slot][M.ENTROPY_SQUASHED] == pytest.approx(-old.mean(), rel=1e-5)
        after_actor, _ = torch_nets(trainer, slot)
        log_ratio = log_probs(after_actor, obs, actions) - old
        k3 = np.mean(np.expm1(log_ratio) - log_ratio)
        assert rows[slot][M.KL_AFTER] > 0
        assert rows[slot][M.KL_AFTER] == pytest.approx(k3, rel=1e-3)


def test_kl_after_is_zero_when_the_actor_does_not_move() -> None:
    trainer = SeedBatchTrainer.from_seeds(CARTPOLE, [0, 1])
    trainer._actor_opt.step = lambda *args, **kwargs: None  # the actor's optimizer takes no step
    rows = trainer.train_iteration()
    # The old log-probs come from the acting forward (one-row GEMVs), the new ones from a batched forward
    # (GEMMs): the same policy up to float32 rounding, so the KLs are at rounding level, not exactly 0
    # (k3 is second order in the log-ratio, k1 first order).
    assert all(0.0 <= r[M.KL_AFTER] < 1e-12 for r in rows)
    assert all(abs(r[M.KL]) < 1e-7 for r in rows)  # every minibatch measured the unchanged policy
    normal = SeedBatchTrainer.from_seeds(CARTPOLE, [0, 1]).train_iteration()
    assert all(r[M.KL_AFTER] > 1e-5 for r in normal)


def test_discrete_squashed_entropy_is_the_entropy() -> None:
    rows = SeedBatchTrainer.from_seeds(CARTPOLE, [0, 1]).train_iteration()
    assert all(r[M.ENTROPY_SQUASHED] == r[M.ENTROPY] for r in rows)


# ---------------------------------------------------------------------------------------- steps_matched
@pytest.mark.parametrize("n, p, mb, parts", [
    (1400, 0.75, 96, 11),  # floor(1050) / 96 -> 11 parts of 128 or 127
    (1400, 0.7499, 96, 11),  # p * N = 1049.86: floor, not round
    (1000, 0.5769, 96, 6),  # p * N = 576.9: floor gives 576 = 6 * 96 (rounding would give 7 parts)
    (1000, 0.576, 96, 6),
    (2101, 0.5, 96, 11),  # p * N = 1050.5
    (300, 1.0, 64, 5),
])
def test_steps_matched_splits_all_transitions_into_methods_3_number_of_minibatches(
        n: int, p: float, mb: int, parts: int) -> None:
    config = PPOConfig(method="steps_matched", subsample_fraction=p, rollout_steps=n, minibatch_size=mb)
    trainer = SeedBatchTrainer([config])
    schedule = trainer._schedule(n)
    assert len(schedule) == parts == math.ceil(kept_count(p, n) / mb)
    sizes = [size for _, size in schedule]
    assert sizes == [len(part) for part in np.array_split(np.arange(n), parts)]
    assert [start for start, _ in schedule] == list(np.cumsum([0, *sizes[:-1]]))
    trainer.close()


def test_steps_matched_takes_as_many_optimizer_steps_as_subsample() -> None:
    subsample = dataclasses.replace(CARTPOLE, method="subsample", subsample_fraction=0.5)
    matched = dataclasses.replace(subsample, method="steps_matched")
    counts = {}
    for config in (subsample, matched):
        trainer = SeedBatchTrainer.from_seeds(config, [0, 1])
        rows = trainer.train_iteration()
        counts[config.method] = list(trainer._actor_opt.steps), [r[M.KEPT_TRANSITIONS] for r in rows]
    # floor(0.5 * 300) = 150 -> 3 minibatches per epoch, 2 epochs
    assert counts["subsample"] == ([6, 6], [150.0, 150.0])
    assert counts["steps_matched"] == ([6, 6], [300.0, 300.0])


# ---------------------------------------------------------------------------------------- diagnostics
@pytest.mark.parametrize("config", [CARTPOLE, HOPPER], ids=["discrete", "continuous"])
def test_gradient_diagnostics_match_an_autograd_computation(config: PPOConfig) -> None:
    config = dataclasses.replace(config, method="subsample", subsample_fraction=0.75, gradient_diagnostics=True)
    trainer = SeedBatchTrainer.from_seeds(config, [0, 3])
    trainer.train_iteration()
    rollouts, _ = trainer.collect_rollout()
    batch, _ = trainer.prepare_batch(rollouts)
    indices = trainer.update_indices(rollouts.lengths)
    rngs = [copy.deepcopy(m.rng_update) for m in trainer.members]
    nets = [torch_nets(trainer, slot)[0] for slot in range(2)]
    rows, _ = trainer.update(batch, indices, rollouts.lengths)
    for slot in range(2):
        actor = nets[slot]
        order = rngs[slot].permutation(indices[slot])
        clip = config.clip_coef

        def grad(rows_: np.ndarray) -> np.ndarray:
            actor.zero_grad()
            out = actor.evaluate(torch.as_tensor(batch.obs[slot, rows_]), torch.as_tensor(batch.actions[slot, rows_]))
            ratio = (out.log_prob - torch.as_tensor(batch.old_log_prob[slot, rows_])).exp()
            adv = torch.as_tensor(batch.advantages[slot, rows_])
            (-torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()).backward()
            return torch.cat([p.grad.double().ravel() for p in actor.parameters()]).numpy()

        minibatches = [order[s:s + config.minibatch_size] for s in range(0, len(order), config.minibatch_size)]
        g, sizes = np.stack([grad(mb) for mb in minibatches]), np.array([len(mb) for mb in minibatches])
        # The kept batch's gradient the diagnostics derive from the minibatches' is autograd's on all of it.
        np.testing.assert_allclose(full_gradient(g, sizes), grad(order), rtol=1e-4, atol=1e-7)
        times = np.sort(order)
        blocks = np.stack([grad(times[a:b]) for a, b in block_bounds(sizes)])
        # One plain backward pass per transition: the batched learner's factored dot products must give
        # the same cosines.
        singles = np.stack([grad(times[t:t + 1]) for t in range(len(times))])
        expected = gradient_noise_stats(g, sizes, blocks, sizes)
        expected.update(per_transition_cosines(singles, times, trainer.members[slot].config.seed,
                                               trainer.members[slot].env_steps))
        # The same keys (whichever estimates this trajectory happens to define), then the same values.
        assert set(rows[slot]) & set(M.GRADIENT_DIAGNOSTICS) == set(expected)
        signal_scale = expected[M.GRAD_NOISE_TRACE] / sizes.sum()  # what the |G|^2 estimates subtract
        for name, value in expected.items():
            slack = 1e-3 * signal_scale if "signal" in name else 1e-5
            assert rows[slot][name] == pytest.approx(value, rel=1e-3, abs=slack), name


# ---------------------------------------------------------------------------------------- coefficients
def test_entropy_coefficient_decays_linearly_per_member() -> None:
    decaying = dataclasses.replace(HOPPER, ent_coef=1e-2, ent_coef_end=0.0)
    constant = dataclasses.replace(HOPPER, seed=1, ent_coef=5e-3, ent_coef_end=None)
    trainer = SeedBatchTrainer([decaying, constant])
    seen = []
    for steps in (0, 512, 1024, 2048, 4096):
        for m in trainer.members:
            m.env_steps = steps
        seen.append([m.coefficients() for m in trainer.members])
    assert [s[0][0] for s in seen] == pytest.approx([1e-2, 7.5e-3, 5e-3, 0.0, 0.0])
    assert [s[1][0] for s in seen] == [5e-3] * 5
    assert all(s[0][1] == 1.0 for s in seen)  # no LR annealing unless asked
    annealed = SeedBatchTrainer([dataclasses.replace(HOPPER, anneal_lr=True)])
    annealed.members[0].env_steps = 512
    assert annealed.members[0].coefficients()[1] == pytest.approx(0.75)


class _MisspeltStats(SeedBatchTrainer):
    """The seed-batched learner with a defect put in: its rollout statistics carry a misspelt metric."""

    @staticmethod
    def _rollout_stats(returns: np.ndarray, values: np.ndarray, old_log_prob: np.ndarray | None) -> dict[str, float]:
        out = SeedBatchTrainer._rollout_stats(returns, values, old_log_prob)
        out["explained_varience"] = out.pop(M.EXPLAINED_VARIANCE, 0.0)
        return out


def test_a_misspelt_metric_is_an_error_not_a_missing_key() -> None:
    # As PPOTrainer's rows: metrics.ordered_row refuses a key that is no metric name.
    trainer = _MisspeltStats.from_seeds(CARTPOLE, [0])
    with pytest.raises(ValueError, match="not metric names: explained_varience"):
        trainer.train_iteration()
    trainer.close()


def test_the_diagnostics_are_timed_as_part_of_the_update() -> None:
    for on in (False, True):
        trainer = SeedBatchTrainer.from_seeds(dataclasses.replace(CARTPOLE, gradient_diagnostics=on), [0, 1])
        trainer.train_iteration()
        timings = trainer.last_timings
        assert set(timings) == {"acting", "gae", "update", "eval", "diagnostics"}
        assert (0.0 < timings["diagnostics"] < timings["update"]) if on else timings["diagnostics"] == 0.0
        trainer.close()
