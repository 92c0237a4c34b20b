"""The PPO trainer: one call per training iteration (rollout -> GAE -> subsample -> update -> evaluate).

Knows torch and gymnasium, nothing of Ray or MLflow. ``PPOTrainer.train_iteration()`` returns the row of
docs/metrics.md for one update: exactly the metrics measured in it, in ``METRIC_NAMES`` order; a
non-finite value stops training and is recorded as ``trainer.divergence``. ``state_dict()`` /
``load_state_dict()`` hold everything needed to continue exactly where training stopped (networks,
optimizers, RNG states, counters, the running episode, a divergence).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Callable
from contextlib import nullcontext
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.func import functional_call, grad, vmap

from trainables.ppo import metrics as M
from trainables.ppo.config import (EVERY_STEP_METHODS, PPOConfig, epoch_order, evaluation_due, make_config,
                                   minibatch_bounds, next_gap, update_indices)
from trainables.ppo.diagnostics import (block_bounds, factored_dots, gradient_noise_stats, transition_cosines,
                                        transition_pairs)
from trainables.ppo.gae import compute_gae, normalize
from trainables.ppo.networks import NumpyActor, make_networks
from trainables.ppo.normalize import ObservationNormalizer, RewardScaler
from trainables.envs import SUPPORTED_SPACES, space_problem  # noqa: F401 - re-exported

EVAL_SEED_OFFSET = 1_000_000
"""Evaluation episode k of a run with seed s is reset with seed EVAL_SEED_OFFSET + 1000 * s + k, so every
evaluation of a run scores the same episodes and only the policy changes between evaluations."""


class Rollout(NamedTuple):
    """The stored transitions of one rollout (N of them; N = T except for Methods 1 and 2).

    obs (N, obs_dim) float32; actions (N,) int64 or (N, act_dim) float32 pre-tanh samples;
    rewards (N,) float64 (for Methods 1/2 the summed rewards); next_obs (N, obs_dim) float32, the
    observation after the transition (the final observation at an episode end);
    terminated (N,) bool; episode_end (N,) bool (terminated or truncated).
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    episode_end: np.ndarray


class Batch(NamedTuple):
    """Update tensors for the N stored transitions: obs (N, obs_dim), actions (N,) or (N, act_dim),
    old_log_prob (N,), advantages (N,) normalised over the full rollout, returns (N,) lambda-returns."""

    obs: torch.Tensor
    actions: torch.Tensor
    old_log_prob: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor


class UpdateResult(NamedTuple):
    """What one update measured.

    metrics: the update's row metrics (``kl``, ``entropy``, ``critic_loss``, ``policy_loss``,
    ``clip_fraction``, ``kl_after``, ``kept_transitions``, and the gradient diagnostics when on).
    steps: (S, 4) float64, one row per optimizer step in the order they ran, columns
    ``metrics.STEP_QUANTITIES`` (policy loss, actor grad norm, critic loss, critic grad norm; the norms
    are total 2-norms before clipping).
    """

    metrics: dict[str, float]
    steps: np.ndarray


def clipped_surrogate(ratio: torch.Tensor, adv: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """Per-transition clipped surrogate min(r A, clip(r, low, high) A), shape of ``ratio`` (B,); the
    policy loss is minus its mean (Schulman et al. 2017, eq. 7)."""
    return torch.min(ratio * adv, ratio.clamp(low, high) * adv)


def make_env(env_id: str) -> gym.Env:
    """The gymnasium environment with its registered time limit."""
    try:
        return gym.make(env_id)
    except gym.error.Error as exc:
        raise ValueError(f"cannot make environment '{env_id}': {exc}") from exc


def check_spaces(env_id: str, envs: list[gym.Env]) -> None:
    """ValueError unless the first of ``envs`` (all made for ``env_id``) has spaces the learners support
    (:func:`space_problem`); the envs are closed first, so a refused environment leaves nothing open."""
    problem = space_problem(envs[0].observation_space, envs[0].action_space)
    if problem is not None:
        for env in envs:
            env.close()
        raise ValueError(f"{env_id}: {problem}; supported: {SUPPORTED_SPACES}")


class PPOTrainer:
    """PPO on one environment that runs on across rollout and episode boundaries."""

    def __init__(self, config: PPOConfig | dict[str, Any],
                 env_factory: Callable[[str], gym.Env] = make_env) -> None:
        """``env_factory(env_id)`` builds the training and the evaluation environment (default:
        ``gym.make`` with the registered time limit)."""
        self.config = config if isinstance(config, PPOConfig) else make_config(dict(config))
        c = self.config
        self.device = torch.device(c.device)
        torch.manual_seed(c.seed)
        seeds = np.random.SeedSequence(c.seed).spawn(4)
        self.rng_act = np.random.default_rng(seeds[0])  # action sampling
        self.rng_update = np.random.default_rng(seeds[1])  # subsample draw and minibatch order
        self.rng_gap = np.random.default_rng(seeds[2])  # Method 2 gap draws
        self.rng_env = np.random.default_rng(seeds[3])  # reset seeds of training episodes

        self.env = env_factory(c.env_id)
        self.eval_env = env_factory(c.env_id)
        check_spaces(c.env_id, [self.env, self.eval_env])
        obs_space, act_space = self.env.observation_space, self.env.action_space
        self.obs_dim = int(obs_space.shape[0])
        self.continuous = isinstance(act_space, gym.spaces.Box)
        if self.continuous:
            self.act_dim = int(act_space.shape[0])
            self.low, self.high = act_space.low.astype(np.float64), act_space.high.astype(np.float64)
        else:  # Discrete (check_spaces)
            self.act_dim = int(act_space.n)
            self.low = self.high = None
        self.actor, self.critic = make_networks(self.obs_dim, self.act_dim, c.d_model, self.low, self.high,
                                                c.log_std_init)
        self.actor.to(self.device)
        self.critic.to(self.device)
        # Parameter lists built once: ``module.parameters()`` walks the module tree on every call.
        self._actor_params = list(self.actor.parameters())
        self._critic_params = list(self.critic.parameters())
        opt_cls = torch.optim.AdamW if c.optimizer == "adamw" else torch.optim.Adam
        # foreach: one multi-tensor kernel per update step instead of a Python loop over parameters
        # (torch picks it by default only on CUDA); on CPU it gives the same numbers as the
        # single-tensor loop (tests/test_update_fast_path.py), unlike ``fused``.
        self.actor_opt = opt_cls(self._actor_params, lr=c.actor_lr, foreach=True)
        self.critic_opt = opt_cls(self._critic_params, lr=c.critic_lr, foreach=True)
        amp = c.mixed_precision
        self.actor_scaler = torch.amp.GradScaler("cuda", enabled=amp)
        self.critic_scaler = torch.amp.GradScaler("cuda", enabled=amp)
        self.obs_norm = ObservationNormalizer((self.obs_dim,)) if c.normalize_observations else None
        self.reward_scaler = RewardScaler(c.gamma) if c.normalize_rewards else None

        # Preallocated rollout storage: the hot loop writes into fixed arrays, it allocates nothing per step.
        T = c.rollout_steps
        self._obs = np.zeros((T, self.obs_dim), dtype=np.float32)
        self._next_obs = np.zeros((T, self.obs_dim), dtype=np.float32)
        if self.continuous:
            self._actions = np.zeros((T, self.act_dim), dtype=np.float32)
        else:
            self._actions = np.zeros(T, dtype=np.int64)
        self._rewards = np.zeros(T, dtype=np.float64)
        self._terminated = np.zeros(T, dtype=bool)
        self._episode_end = np.zeros(T, dtype=bool)

        # Counters and the running episode.
        self.env_steps = 0
        self.last_eval_return = math.nan
        """The latest evaluation's mean return (NaN before the first), held between evaluations."""
        self.divergence: M.Divergence | None = None
        """Where training met its first non-finite value; set, it stops training (``done``)."""
        self.last_timings: dict[str, float] = {}
        self._diagnostics_seconds = 0.0
        self._countdown = 0  # Methods 1/2: steps to skip before the next stored one
        self._pending_reward = 0.0  # Methods 1/2: rewards of skipped steps not yet stored
        self._start_episode()

    # ------------------------------------------------------------------ episodes
    def _start_episode(self) -> None:
        self._episode_seed = int(self.rng_env.integers(2**31 - 1))
        self._raw_obs, _ = self.env.reset(seed=self._episode_seed)
        self._episode_actions: list[Any] = []
        self._episode_return = 0.0

    @property
    def updates(self) -> int:
        """Updates run so far: every method collects ``rollout_steps`` environment steps per update."""
        return self.env_steps // self.config.rollout_steps

    @property
    def budget_spent(self) -> bool:
        """True once ``total_steps`` environment steps have been collected."""
        return self.env_steps >= self.config.total_steps

    @property
    def done(self) -> bool:
        """True once the budget is spent or training diverged."""
        return self.budget_spent or self.divergence is not None

    def _normalize_obs(self, raw: np.ndarray, update: bool) -> np.ndarray:
        if self.obs_norm is None:
            return np.asarray(raw, dtype=np.float32)
        return self.obs_norm(raw, update)

    # ------------------------------------------------------------------ rollout
    def collect_rollout(self, actor: NumpyActor | None = None) -> tuple[Rollout, list[float]]:
        """Run the policy for ``rollout_steps`` environment steps; returns the stored transitions and
        the returns of the episodes that finished.

        vanilla / subsample / steps_matched store every step. skip_k (Method 1) stores every K-th step
        and random_skip_k (Method 2) steps K or K+1 apart; both sum the rewards of the skipped steps into
        the next stored transition and always store an episode's last step. This is the paper's
        procedure with its flaws kept on purpose: the summed rewards were earned by earlier actions, so
        credit goes to the wrong action, and GAE then discounts across a K-step gap with a single gamma.
        """
        c = self.config
        actor = actor or NumpyActor(self.actor, self.low, self.high)
        every_step = c.method in EVERY_STEP_METHODS
        obs_buf, next_buf, act_buf = self._obs, self._next_obs, self._actions
        rew_buf, term_buf, end_buf = self._rewards, self._terminated, self._episode_end
        # The hot loop reads locals only (no attribute lookups per step); the running-episode state is
        # written back to the trainer at episode ends and after the loop.
        env_step, rng, scaler, obs_norm = self.env.step, self.rng_act, self.reward_scaler, self.obs_norm
        sample, to_env = actor.sample, (actor.to_env if actor.continuous else None)
        asarray, float32 = np.asarray, np.float32
        raw, episode_actions, episode_return = self._raw_obs, self._episode_actions, self._episode_return
        pending, countdown = self._pending_reward, self._countdown
        finished: list[float] = []
        n = 0
        for _ in range(c.rollout_steps):
            obs = asarray(raw, dtype=float32) if obs_norm is None else obs_norm(raw, True)
            store = every_step or countdown == 0
            action = sample(obs, rng)
            env_action = to_env(action) if to_env else action
            raw_next, reward, terminated, truncated, _ = env_step(env_action)
            episode_actions.append(env_action)
            reward = float(reward)
            episode_return += reward
            episode_end = terminated or truncated
            pending += scaler(reward, episode_end) if scaler else reward
            if store or episode_end:
                # next_obs of a transition followed by another of the same episode is that one's obs;
                # it is filled in after the loop, in one vectorised copy.
                obs_buf[n] = obs
                act_buf[n] = action
                rew_buf[n] = pending
                term_buf[n] = terminated
                end_buf[n] = episode_end
                pending = 0.0
                n += 1
                if not every_step:
                    countdown = next_gap(c, self.rng_gap) - 1
            elif not every_step:
                countdown -= 1
            if episode_end:
                # The final observation, not the reset one: truncation bootstraps from it (gae.py).
                next_buf[n - 1] = self._normalize_obs(raw_next, update=False)
                finished.append(episode_return)
                countdown = 0  # the first step of the next episode is always stored
                self._start_episode()
                raw, episode_actions, episode_return = self._raw_obs, self._episode_actions, self._episode_return
            else:
                raw = raw_next
        self._raw_obs, self._episode_actions, self._episode_return = raw, episode_actions, episode_return
        self._pending_reward, self._countdown = pending, countdown
        if n > 1:
            # The stored transition i < n - 1 that did not end its episode leads to stored state i + 1.
            follows = ~end_buf[:n - 1]
            next_buf[:n - 1][follows] = obs_buf[1:n][follows]
        if n > 0 and not end_buf[n - 1]:
            next_buf[n - 1] = self._normalize_obs(raw, update=False)
        self.env_steps += c.rollout_steps
        rollout = Rollout(obs_buf[:n].copy(), act_buf[:n].copy(), rew_buf[:n].copy(),
                          next_buf[:n].copy(), term_buf[:n].copy(), end_buf[:n].copy())
        return rollout, finished

    # ------------------------------------------------------------------ update
    def _tensor(self, x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, device=self.device)

    def prepare_batch(self, rollout: Rollout) -> tuple[Batch, dict[str, float]]:
        """One batched pass for old log-probs and values, then GAE on the full rollout.

        Returns the update batch and the rollout's pre-update metrics: ``value_bias``, ``return_mean``,
        ``explained_variance`` unless the returns are degenerate (``metrics.rollout_metrics``), and for a
        continuous policy ``entropy_squashed`` = -mean(old log-prob) over the N stored transitions.
        """
        c = self.config
        obs, next_obs = self._tensor(rollout.obs), self._tensor(rollout.next_obs)
        actions = self._tensor(rollout.actions)
        n = len(rollout.rewards)
        with torch.no_grad():
            old_log_prob = self.actor.evaluate(obs, actions).log_prob
            # One device-to-host copy for the values, the next values and the mean old log-prob.
            host = torch.cat((self.critic(obs).double(), self.critic(next_obs).double(),
                              old_log_prob.double().mean().reshape(1))).cpu().numpy()
        values, next_values, mean_log_prob = host[:n], host[n:2 * n], float(host[2 * n])
        # truncation_bootstrap=False is the notebooks' behaviour: a time-limit end counts as terminal.
        terminal = rollout.terminated if c.truncation_bootstrap else rollout.episode_end
        gae = compute_gae(rollout.rewards, values, next_values, terminal, rollout.episode_end,
                          c.gamma, c.gae_lambda)
        stats = M.rollout_metrics(gae.returns, values)
        if self.continuous:
            # -log pi_old(a|s) of the action the env received (tanh log-det and bounds included),
            # averaged over the rollout: a Monte-Carlo estimate of the acting policy's entropy.
            stats[M.ENTROPY_SQUASHED] = -mean_log_prob
        batch = Batch(obs, actions, old_log_prob,
                      self._tensor(normalize(gae.advantages).astype(np.float32)),
                      self._tensor(gae.returns.astype(np.float32)))
        return batch, stats

    def update_indices(self, n: int) -> np.ndarray:
        """Indices of the transitions that enter this update's gradient steps (``config.update_indices``
        with the update stream)."""
        return update_indices(self.config, n, self.rng_update)

    def minibatch_bounds(self, count: int) -> list[tuple[int, int]]:
        """(start, stop) of each minibatch within an epoch's permutation of ``count`` indices
        (``config.minibatch_bounds``)."""
        return minibatch_bounds(self.config, count)

    def _coefficients(self) -> tuple[float, float]:
        """(entropy coefficient, learning-rate factor) at the current training progress."""
        return self.config.coefficients(self.env_steps)

    def update(self, batch: Batch, indices: np.ndarray) -> UpdateResult:
        """PPO update on ``batch[indices]``: clipped surrogate plus entropy bonus for the actor, value MSE
        for the critic; separate optimizers, gradient clips and (on CUDA) fp16 gradient scalers.

        Then ``kl_after`` over all N transitions of ``batch``, and ``kept_transitions``, the transitions
        any epoch trained on; with ``gradient_diagnostics``, the diagnostics at the pre-update parameters
        on the first epoch's transitions.
        """
        c = self.config
        ent_coef, lr_factor = self._coefficients()
        for opt, lr in ((self.actor_opt, c.actor_lr), (self.critic_opt, c.critic_lr)):
            for group in opt.param_groups:
                group["lr"] = lr * lr_factor
        autocast = (torch.autocast(device_type="cuda", dtype=torch.float16)
                    if c.mixed_precision else nullcontext())
        actor, critic = self.actor, self.critic
        clip_low, clip_high = 1 - c.clip_coef, 1 + c.clip_coef
        diagnostics: dict[str, float] = {}
        self._diagnostics_seconds = 0.0
        used = np.zeros(len(batch.returns), dtype=bool)  # the transitions any epoch trained on
        # Per-minibatch statistics stay tensors until the end of the update: one host sync per update
        # instead of seven per minibatch (on CUDA each float(tensor) waits for the device).
        stats: list[torch.Tensor] = []
        for epoch in range(c.update_epochs):
            order_np = epoch_order(c, indices, self.rng_update)
            used[order_np] = True
            bounds = self.minibatch_bounds(len(order_np))
            order = self._tensor(order_np)
            if epoch == 0 and c.gradient_diagnostics and (self.updates - 1) % c.gradient_diagnostics_every == 0:
                start_time = time.perf_counter()
                diagnostics = self.gradient_diagnostics(batch, order_np, bounds)
                self._diagnostics_seconds = time.perf_counter() - start_time
            # One gather per epoch; every minibatch is then a contiguous slice (a view, no copy) of it,
            # holding exactly the rows batch[order[start:stop]] would give.
            obs_e = batch.obs[order]
            act_e, old_e = batch.actions[order], batch.old_log_prob[order]
            adv_e, ret_e = batch.advantages[order], batch.returns[order]
            for start, stop in bounds:
                mb = slice(start, stop)
                obs, adv = obs_e[mb], adv_e[mb]
                with autocast:
                    out = actor.evaluate(obs, act_e[mb])
                    log_ratio = out.log_prob.float() - old_e[mb]
                    ratio = log_ratio.exp()
                    policy_loss = -clipped_surrogate(ratio, adv, clip_low, clip_high).mean()
                    entropy = out.entropy.float().mean()
                    actor_loss = policy_loss - ent_coef * entropy
                actor_norm = self._step(self._actor_params, self.actor_opt, self.actor_scaler, actor_loss,
                                        c.actor_max_grad_norm)
                with autocast:
                    critic_loss = ((critic(obs).float() - ret_e[mb]) ** 2).mean()
                critic_norm = self._step(self._critic_params, self.critic_opt, self.critic_scaler,
                                         critic_loss, c.critic_max_grad_norm)
                with torch.no_grad():
                    # kl: KL(old || new) with the plain estimator mean(old_logp - new_logp) ("k1") on the
                    # minibatch before its step, as the author's notebooks log it; it can be negative.
                    stats.append(torch.stack([
                        -log_ratio.mean(), entropy, critic_loss, policy_loss,
                        ((ratio - 1.0).abs() > c.clip_coef).float().mean(),
                        actor_norm.float(), critic_norm.float()]).float())
        kl_after = self.kl_after(batch)
        # The one host sync of the update: float32 statistics widen to float64 exactly.
        values = torch.cat((torch.stack(stats).double().flatten(), kl_after.reshape(1))).tolist()
        table, width = values[:-1], 7
        rows = [table[i:i + width] for i in range(0, len(table), width)]
        # Summed in Python, minibatch by minibatch, so the means are exactly those of float-by-float sums.
        sums = [0.0] * 5
        for row in rows:
            for i in range(5):
                sums[i] += row[i]
        names = (M.KL, M.ENTROPY, M.CRITIC_LOSS, M.POLICY_LOSS, M.CLIP_FRACTION)
        metrics = {name: total / len(rows) for name, total in zip(names, sums)}
        metrics[M.KL_AFTER] = values[-1]
        metrics[M.KEPT_TRANSITIONS] = float(used.sum())
        metrics.update(diagnostics)
        # Columns in STEP_QUANTITIES order: policy loss, actor grad norm, critic loss, critic grad norm.
        steps = np.array(rows, dtype=np.float64)[:, [3, 5, 2, 6]]
        return UpdateResult(metrics, steps)

    def kl_after(self, batch: Batch) -> torch.Tensor:
        """KL(old || new) after the update over all N transitions of ``batch`` (kept or not), a 0-dim
        float64 tensor: mean((r - 1) - log r), r = exp(new_logp - old_logp), the "k3" estimator
        (Schulman, "Approximating KL Divergence", 2020): unbiased, never negative, exactly 0 when the
        parameters did not move. One batched no-grad pass; (r - 1) - log r is computed as
        expm1(log r) - log r, which keeps its x^2 / 2 size for small log r instead of rounding it away."""
        with torch.no_grad():
            new_log_prob = self.actor.evaluate(batch.obs, batch.actions).log_prob
            log_ratio = new_log_prob.double() - batch.old_log_prob.double()
            return (torch.expm1(log_ratio) - log_ratio).mean()

    def policy_gradients(self, batch: Batch, bounds: list[tuple[int, int]]) -> torch.Tensor:
        """(n, P) float32 gradients g_i of the policy loss on the n minibatches ``batch[start:stop]`` at the
        current actor parameters, flattened over the actor's parameters in ``named_parameters`` order.

        The loss is the update's clipped surrogate alone (no entropy bonus). All minibatches go through
        one ``vmap`` of ``grad`` over a (n, b_max) padded batch: a padded slot repeats its minibatch's
        first transition with weight 0, so it adds nothing and stays finite; a real one has weight 1/b_i.
        """
        c = self.config
        clip_low, clip_high = 1 - c.clip_coef, 1 + c.clip_coef
        sizes = [stop - start for start, stop in bounds]
        width = max(sizes)
        index = np.empty((len(bounds), width), dtype=np.int64)
        weight = np.zeros((len(bounds), width), dtype=np.float32)
        for i, (start, stop) in enumerate(bounds):
            index[i, :stop - start] = np.arange(start, stop)
            index[i, stop - start:] = start
            weight[i, :stop - start] = 1.0 / (stop - start)
        index_t = self._tensor(index)
        params = {name: p.detach() for name, p in self.actor.named_parameters()}
        actor = self.actor

        def loss(p: dict[str, torch.Tensor], obs: torch.Tensor, act: torch.Tensor, old: torch.Tensor,
                 adv: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
            ratio = (functional_call(actor, p, (obs, act)).log_prob.float() - old).exp()
            return -(clipped_surrogate(ratio, adv, clip_low, clip_high) * w).sum()

        grads = vmap(grad(loss), in_dims=(None, 0, 0, 0, 0, 0))(
            params, batch.obs[index_t], batch.actions[index_t], batch.old_log_prob[index_t],
            batch.advantages[index_t], self._tensor(weight))
        return torch.cat([grads[name].reshape(len(bounds), -1) for name in params], dim=1)

    def gradient_diagnostics(self, batch: Batch, order: np.ndarray, bounds: list[tuple[int, int]]
                             ) -> dict[str, float]:
        """docs/metrics.md's gradient diagnostics of one epoch at the current (pre-update) actor
        parameters: ``order`` (indices into ``batch``) is the epoch's transitions in minibatch order and
        ``bounds`` its minibatches.

        G, the gradient on all B used transitions, follows from the minibatch gradients without another
        backward pass (``diagnostics.full_gradient``). The blocks are the same transitions in rollout order
        cut at the minibatches' sizes; the per-transition gradients' dot products come from their factored
        form (:meth:`transition_factors`).
        """
        sizes = np.array([stop - start for start, stop in bounds], dtype=np.float64)
        times = np.sort(order)
        in_time = Batch(*(t[self._tensor(times)] for t in batch))
        with torch.no_grad():
            g = self.policy_gradients(Batch(*(t[self._tensor(order)] for t in batch)), bounds)
            blocks = self.policy_gradients(in_time, block_bounds(sizes))
        out = gradient_noise_stats(g.double().cpu().numpy(), sizes, blocks.double().cpu().numpy(), sizes)
        dots, norms_sq = factored_dots(*self.transition_factors(in_time))
        out.update(transition_cosines(transition_pairs(times, self.config.seed, self.env_steps), dots, norms_sq))
        return out

    def transition_factors(self, batch: Batch) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray | None]:
        """The per-transition policy-loss gradients of ``batch``'s rows in factored form
        (``diagnostics.factored_dots``), at the current actor parameters, from one forward and one backward
        pass of the summed loss: each Linear layer's input (a forward hook) and the gradient with respect to
        its output, and for a continuous actor the per-row log-std gradient (the log-std expanded to one row
        per transition, so the sum's gradient keeps the rows apart)."""
        c = self.config
        linears = [m for m in self.actor.net if isinstance(m, nn.Linear)]
        captured: list[tuple[torch.Tensor, torch.Tensor]] = []
        hooks = [m.register_forward_hook(lambda _m, inputs, output: captured.append((inputs[0], output)))
                 for m in linears]
        replaced: dict[str, torch.Tensor] = {}
        if self.continuous:
            log_std = self.actor.log_std.detach()
            replaced["log_std"] = log_std.expand(len(batch.returns), -1).clone().requires_grad_(True)
        try:
            with torch.enable_grad():
                out = functional_call(self.actor, replaced, (batch.obs, batch.actions))
                ratio = (out.log_prob.float() - batch.old_log_prob).exp()
                loss = -clipped_surrogate(ratio, batch.advantages, 1 - c.clip_coef, 1 + c.clip_coef).sum()
                grads = torch.autograd.grad(loss, [output for _, output in captured] + list(replaced.values()))
        finally:
            for hook in hooks:
                hook.remove()
        factors = [(x.detach().cpu().numpy(), d.cpu().numpy()) for (x, _), d in zip(captured, grads)]
        extra = grads[-1].cpu().numpy() if self.continuous else None
        return factors, extra

    @staticmethod
    def _step(params: list[nn.Parameter], opt: torch.optim.Optimizer, scaler: torch.amp.GradScaler,
              loss: torch.Tensor, max_norm: float) -> torch.Tensor:
        """One gradient step on ``loss`` for the network whose parameters are ``params``; returns the
        gradients' total 2-norm before clipping (a 0-dim tensor, not synced)."""
        opt.zero_grad(set_to_none=True)
        if not scaler.is_enabled():
            # Without fp16 the scaler is the identity (scale, unscale_ and update do nothing); skipping
            # it saves its per-call bookkeeping on every minibatch.
            loss.backward()
            norm = (nn.utils.clip_grad_norm_(params, max_norm) if max_norm > 0
                    else nn.utils.get_total_norm([p.grad for p in params if p.grad is not None]))
            opt.step()
            return norm
        scaler.scale(loss).backward()
        scaler.unscale_(opt)  # the norm of the true gradient; scaler.step does not unscale twice
        norm = (nn.utils.clip_grad_norm_(params, max_norm) if max_norm > 0
                else nn.utils.get_total_norm([p.grad for p in params if p.grad is not None]))
        scaler.step(opt)
        scaler.update()
        return norm

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, episodes: int | None = None) -> float:
        """Mean return of deterministic episodes (argmax, or tanh of the mean) on the evaluation env.

        Episode k is reset with a fixed seed (see EVAL_SEED_OFFSET); observation statistics are frozen.
        """
        c = self.config
        actor = NumpyActor(self.actor, self.low, self.high)
        deterministic, to_env = actor.deterministic, (actor.to_env if actor.continuous else None)
        env_step, normalize_obs = self.eval_env.step, self._normalize_obs
        returns = []
        for k in range(episodes or c.eval_episodes):
            raw, _ = self.eval_env.reset(seed=EVAL_SEED_OFFSET + 1000 * c.seed + k)
            total, finished = 0.0, False
            while not finished:
                action = deterministic(normalize_obs(raw, update=False))
                raw, reward, terminated, truncated, _ = env_step(to_env(action) if to_env else action)
                total += float(reward)
                finished = terminated or truncated
            returns.append(total)
        return float(np.mean(returns))

    # ------------------------------------------------------------------ one iteration
    def train_iteration(self) -> dict[str, float]:
        """Collect one rollout, update once, evaluate when due; returns the update's row (docs/metrics.md).

        The row holds exactly what this update measured, in ``METRIC_NAMES`` order. When a checked
        quantity is non-finite (:meth:`find_divergence`), ``divergence`` is set, ``done`` becomes true,
        the evaluation of this update is skipped and the row is returned as it is.
        """
        if self.done:
            raise RuntimeError(self._finished_message())
        c = self.config
        t0 = time.perf_counter()
        steps_before = self.env_steps
        rollout, finished = self.collect_rollout()
        t1 = time.perf_counter()
        batch, rollout_stats = self.prepare_batch(rollout)
        indices = self.update_indices(len(rollout.rewards))
        t2 = time.perf_counter()
        result = self.update(batch, indices)
        t3 = time.perf_counter()
        measured: dict[str, float] = {M.ENV_STEPS: float(self.env_steps)}
        if finished:
            measured[M.TRAIN_RETURN] = float(np.mean(finished))
        measured.update(result.metrics)
        measured.update(rollout_stats)
        if not self.continuous:
            measured[M.ENTROPY_SQUASHED] = result.metrics[M.ENTROPY]  # a categorical policy is not squashed
        divergence = self.find_divergence(result.steps, measured)
        due = evaluation_due(c, self.updates, steps_before, self.env_steps)
        if divergence is None and due:
            measured[M.EVAL_RETURN] = self.last_eval_return = self.evaluate()
            if not math.isfinite(self.last_eval_return):
                divergence = self._divergence(M.EVAL_RETURN, self.last_eval_return)
        t4 = time.perf_counter()
        self.last_timings = {"acting": t1 - t0, "gae": t2 - t1, "update": t3 - t2, "eval": t4 - t3,
                             "diagnostics": self._diagnostics_seconds}
        measured[M.SPS] = (self.env_steps - steps_before) / (t4 - t0)
        self.divergence = divergence
        return M.ordered_row(measured)

    def find_divergence(self, steps: np.ndarray, measured: dict[str, float]) -> M.Divergence | None:
        """The first non-finite quantity of this update, or None, in the fixed order of
        ``metrics.STEP_QUANTITIES``: every optimizer step in the order they ran (policy loss, actor grad
        norm, critic loss, critic grad norm), then ``measured`` in ``METRIC_NAMES`` order.

        ``steps`` is ``UpdateResult.steps`` (S, 4). With ``mixed_precision`` the gradient norms are not
        checked: the fp16 gradient scaler meets non-finite gradients by design and skips those steps.
        """
        check = np.ones(len(M.STEP_QUANTITIES), dtype=bool)
        if self.config.mixed_precision:
            for name in (M.ACTOR_GRAD_NORM, M.CRITIC_GRAD_NORM):
                check[M.STEP_QUANTITIES.index(name)] = False
        bad = ~np.isfinite(steps) & check
        if bad.any():
            step, column = np.argwhere(bad)[0]  # row-major: the earliest step, then its first quantity
            return self._divergence(M.STEP_QUANTITIES[column], float(steps[step, column]))
        for name in M.METRIC_NAMES:
            if name in measured and not math.isfinite(measured[name]):
                return self._divergence(name, measured[name])
        return None

    def _divergence(self, metric: str, value: float) -> M.Divergence:
        return M.Divergence(update=self.updates, env_steps=self.env_steps, metric=metric, value=float(value))

    def _finished_message(self) -> str:
        if self.divergence is not None:
            d = self.divergence
            return (f"training diverged: {d.metric} = {d.value} at update {d.update} "
                    f"(env_steps={d.env_steps}); it cannot continue")
        return f"training is complete: env_steps={self.env_steps} >= total_steps={self.config.total_steps}"

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training exactly: networks, optimizers, gradient scalers, RNG
        states, counters, a divergence, normaliser statistics and the running episode (its reset seed
        and actions, replayed on restore because gymnasium environments cannot be saved in general)."""
        return {
            "config": self.config.to_dict(),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "actor_scaler": self.actor_scaler.state_dict(),
            "critic_scaler": self.critic_scaler.state_dict(),
            "rng": {name: getattr(self, name).bit_generator.state
                    for name in ("rng_act", "rng_update", "rng_gap", "rng_env")},
            "torch_rng": torch.get_rng_state(),
            "counters": {"env_steps": self.env_steps, "last_eval_return": self.last_eval_return,
                         "countdown": self._countdown, "pending_reward": self._pending_reward},
            "divergence": None if self.divergence is None else dataclasses.asdict(self.divergence),
            "episode": {"seed": self._episode_seed, "actions": list(self._episode_actions),
                        "return": self._episode_return, "raw_obs": np.array(self._raw_obs)},
            "obs_norm": self.obs_norm.stats.state_dict() if self.obs_norm else None,
            "reward_scaler": self.reward_scaler.state_dict() if self.reward_scaler else None,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a ``state_dict()``; the trainer must have been built with the same config."""
        saved = make_config(state["config"])
        if saved != self.config:
            diff = {k: (v, getattr(self.config, k)) for k, v in saved.to_dict().items()
                    if getattr(self.config, k) != v}
            raise ValueError(f"state was saved with a different config (saved, current): {diff}")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.actor_scaler.load_state_dict(state["actor_scaler"])
        self.critic_scaler.load_state_dict(state["critic_scaler"])
        for name, rng_state in state["rng"].items():
            getattr(self, name).bit_generator.state = rng_state
        torch.set_rng_state(state["torch_rng"])
        counters = state["counters"]
        self.env_steps, self.last_eval_return = int(counters["env_steps"]), float(counters["last_eval_return"])
        self._countdown, self._pending_reward = int(counters["countdown"]), float(counters["pending_reward"])
        self.divergence = None if state["divergence"] is None else M.Divergence(**state["divergence"])
        if self.obs_norm is not None:
            self.obs_norm.stats.load_state_dict(state["obs_norm"])
        if self.reward_scaler is not None:
            self.reward_scaler.load_state_dict(state["reward_scaler"])
        episode = state["episode"]
        self._episode_seed = int(episode["seed"])
        raw, _ = self.env.reset(seed=self._episode_seed)
        for action in episode["actions"]:
            raw, *_ = self.env.step(action)
        if not np.allclose(raw, episode["raw_obs"], atol=1e-6):
            warnings.warn(f"{self.config.env_id}: replaying the running episode did not reproduce its "
                          "observation; training continues from the replayed state", stacklevel=2)
        self._raw_obs = raw
        self._episode_actions = list(episode["actions"])
        self._episode_return = float(episode["return"])

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> PPOTrainer:
        """A trainer rebuilt from a ``state_dict()``."""
        trainer = cls(make_config(state["config"]))
        trainer.load_state_dict(state)
        return trainer

    def close(self) -> None:
        self.env.close()
        self.eval_env.close()
