"""Seed-batched PPO: S independent learners of one configuration trained together in one process.

A trustworthy threshold p* needs many seeds per p. ``SeedBatchTrainer`` trains S learners that differ only
in their seed (and, if wanted, in a few scalar hyperparameters, :data:`PER_MEMBER_FIELDS`) so that every
forward pass, backward pass and optimizer step serves all S at once: the per-operation overhead that
dominates a small network's update is paid once per batch instead of once per seed (the idea behind
PureJaxRL's vmap over seeds; here with numpy on one CPU core).

Each member is exactly the learner ``PPOTrainer`` (``trainables/ppo/trainer.py``) runs for its config:
the same ``SeedSequence(seed).spawn(4)`` streams (action sampling, subsample draw and minibatch order,
Method 2 gaps, episode reset seeds), the same initial weights (``torch.manual_seed(seed)``, then the
actor, then the critic, with ``networks.py``'s modules), the same rollout (next observations, the
time-limit truncation bootstrap, Methods 1/2 storage), GAE, subsample and minibatch draws, update, metrics
and evaluation schedule and episodes (``EVAL_SEED_OFFSET``). The arithmetic differs from the torch
trainer's only in float rounding (numpy/OpenBLAS instead of torch/MKL; tests/test_batched_vs_torch.py
measures how close). Within this learner a member's numbers do not depend on the other members: a seed
trained in a batch of 5 gives bit for bit the rows it gives in a batch of 1 (every stacked operation
works per member, one BLAS call per member's matrix, reductions along a member's own rows only).

The network arithmetic (stacked forward and backward passes, Adam/AdamW, gradient clipping) is in
:mod:`trainables.ppo.stacked`, which says why it is numpy and not torch; the lockstep environments are in
:mod:`trainables.ppo.lockstep`.

Divergence (docs/metrics.md): a member whose row holds a non-finite metric, or whose actor or critic
gradient norm or minibatch loss became non-finite during the update, gets its ``Divergence`` (the first
non-finite quantity in PPOTrainer's order, ``metrics.STEP_QUANTITIES``: every optimizer step in the order
they ran, then the row's metrics in ``METRIC_NAMES`` order), that update's row is returned as it is, and the member stops: it is taken out of
the stacked arrays (its parameters and optimizer state are kept as they were after that update), its
environment is no longer stepped and its later rows are ``None``. The other members' numbers do not change.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections import defaultdict
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch

from trainables.ppo import metrics as M
from trainables.ppo.config import (EVERY_STEP_METHODS, ConfigError, PPOConfig, epoch_order, evaluation_due,
                                   make_config, minibatch_bounds, next_gap, update_indices)
from trainables.ppo.diagnostics import factored_dots, gradient_noise_stats, transition_cosines, transition_pairs
from trainables.ppo.gae import compute_gae, normalize
from trainables.ppo.lockstep import GymEnvs, member_envs
from trainables.ppo.metrics import Divergence
from trainables.ppo.networks import LOG_STD_MAX, LOG_STD_MIN, discrete_hidden, make_networks, relu_layers
from trainables.ppo.normalize import ObservationNormalizer, RewardScaler
from trainables.ppo.stacked import (CategoricalHead, Layout, StackedAdam, TanhGaussianHead, Workspace,
                                    clip_grad_norm, max_last, mlp_backward, mlp_deltas, mlp_forward,
                                    surrogate_grad, value_loss_grad)
from trainables.ppo.trainer import EVAL_SEED_OFFSET, check_spaces, make_env

PER_MEMBER_FIELDS: tuple[str, ...] = (
    "seed", "actor_lr", "critic_lr", "clip_coef", "ent_coef", "ent_coef_end", "gamma", "gae_lambda",
    "actor_max_grad_norm", "critic_max_grad_norm",
)
"""The config fields in which the members of one batch may differ; all other fields must agree."""

ROLLOUT_BLOCK = 256
"""Rows per block of the forward passes over a whole rollout (old log-probs, values, kl_after)."""

GRAD_NORM_NAMES: tuple[str, str] = (M.ACTOR_GRAD_NORM, M.CRITIC_GRAD_NORM)
"""``Divergence.metric`` of a non-finite pre-clip gradient norm of the actor / the critic."""

_STAT_NAMES: tuple[str, ...] = (M.KL, M.ENTROPY, M.CRITIC_LOSS, M.POLICY_LOSS, M.CLIP_FRACTION)

_BLAS = None


def _blas_controller() -> Any:
    """threadpoolctl's controller of the loaded BLAS libraries, built once (building it scans them)."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController

        _BLAS = ThreadpoolController()
    return _BLAS


def check_member_configs(configs: Sequence[PPOConfig | dict[str, Any]]) -> tuple[PPOConfig, ...]:
    """The members' configs as PPOConfigs; ConfigError unless they agree on every field outside
    :data:`PER_MEMBER_FIELDS` and run on the CPU without mixed precision."""
    if len(configs) == 0:
        raise ConfigError("SeedBatchTrainer needs at least one member config")
    members = tuple(c if isinstance(c, PPOConfig) else make_config(dict(c)) for c in configs)
    first = members[0]
    for i, c in enumerate(members[1:], start=1):
        for field in dataclasses.fields(PPOConfig):
            if field.name in PER_MEMBER_FIELDS:
                continue
            mine, theirs = getattr(c, field.name), getattr(first, field.name)
            if mine != theirs:
                raise ConfigError(
                    f"member {i} has {field.name}={mine!r} but member 0 has {field.name}={theirs!r}: the "
                    f"members of a SeedBatchTrainer may differ only in {', '.join(PER_MEMBER_FIELDS)}")
    if first.mixed_precision:
        raise ConfigError("mixed_precision=True needs a CUDA device; SeedBatchTrainer runs on the CPU "
                          "only, PPOTrainer (trainables.ppo.trainer) is the learner for fp16 autocast")
    if first.device != "cpu":
        raise ConfigError(f"device={first.device!r}: SeedBatchTrainer runs on the CPU only; "
                          "PPOTrainer (trainables.ppo.trainer) is the learner for a CUDA device")
    return members


class SeedRollouts(NamedTuple):
    """One rollout of every live member, member-major, padded to the longest member (Methods 1/2 store
    different counts; every other method stores N = T for all).

    obs (S, N, obs_dim) float32; actions (S, N) int64 or (S, N, act_dim) float32 pre-tanh samples;
    rewards (S, N) float64; next_obs (S, N, obs_dim) float32; terminated, episode_end (S, N) bool;
    lengths (S,) int64, the stored transitions of each member; policy_out (S, N, out) float32, the actor's
    output (logits or means) that the action was drawn from.
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    episode_end: np.ndarray
    lengths: np.ndarray
    policy_out: np.ndarray


class SeedBatch(NamedTuple):
    """Update arrays of every live member (padded as :class:`SeedRollouts`): obs (S, N, obs_dim), actions,
    old_log_prob (S, N), advantages (S, N) normalised over each member's full rollout, returns (S, N)
    lambda-returns, all float32 (actions as stored); squash (S, N) the tanh log-det term (continuous) or
    None."""

    obs: np.ndarray
    actions: np.ndarray
    old_log_prob: np.ndarray
    advantages: np.ndarray
    returns: np.ndarray
    squash: np.ndarray | None


class _Member:
    """One learner's state that is not in the stacked arrays: its config, RNG streams, normalisers, the
    running episode, counters and, once stopped, its divergence and final parameters."""

    def __init__(self, config: PPOConfig, obs_dim: int) -> None:
        self.config = config
        seeds = np.random.SeedSequence(config.seed).spawn(4)
        self.rng_act = np.random.default_rng(seeds[0])  # action sampling
        self.rng_update = np.random.default_rng(seeds[1])  # subsample draw and minibatch order
        self.rng_gap = np.random.default_rng(seeds[2])  # Method 2 gap draws
        self.rng_env = np.random.default_rng(seeds[3])  # reset seeds of training episodes
        self.obs_norm = ObservationNormalizer((obs_dim,)) if config.normalize_observations else None
        self.reward_scaler = RewardScaler(config.gamma) if config.normalize_rewards else None
        self.episode_seed = 0
        self.episode_actions: list[Any] = []
        self.episode_return = 0.0
        self.episode_length = 0
        self.countdown = 0  # Methods 1/2: steps to skip before the next stored one
        self.pending_reward = 0.0  # Methods 1/2: rewards of skipped steps not yet stored
        self.env_steps = 0
        self.updates = 0
        self.last_eval_return = math.nan
        self.divergence: Divergence | None = None
        self.frozen: dict[str, Any] | None = None

    def coefficients(self) -> tuple[float, float]:
        """(entropy coefficient, learning-rate factor) at the current training progress (as PPOTrainer)."""
        return self.config.coefficients(self.env_steps)

    def normalize_obs(self, raw: np.ndarray, update: bool) -> np.ndarray:
        if self.obs_norm is None:
            return np.asarray(raw, dtype=np.float32)
        return self.obs_norm(raw, update)


class _Policy:
    """The live members' actor for acting: one batched forward for one observation per member.

    Built after each update (the parameters do not change during a rollout or an evaluation). The layers
    write into buffers allocated once; ``forward`` returns the output buffer, which the caller may modify
    and which the next ``forward`` overwrites.
    """

    def __init__(self, weights: list[np.ndarray], biases: list[np.ndarray], log_std: np.ndarray | None,
                 low: np.ndarray | None, high: np.ndarray | None) -> None:
        # The biases as contiguous copies: a (S, 1, width) view into the flat parameters has a member
        # stride of a whole network, and numpy's one-row addition with such an operand took 1.1 us
        # against 0.4 us (2-3 us of a 13-16 us CartPole forward).
        biases = [np.ascontiguousarray(b) for b in biases]
        self.weights, self.biases = weights, biases
        stack = weights[0].shape[0]
        self._hidden = [(w, b, np.empty((stack, 1, w.shape[2]), dtype=np.float32))
                        for w, b in zip(weights[:-1], biases[:-1])]
        self._out_w, self._out_b = weights[-1], biases[-1]
        n_out = weights[-1].shape[2]
        self._out = np.empty((stack, 1, n_out), dtype=np.float32)
        self._out_rows = self._out[:, 0, :]
        self._out_columns = [self._out_rows[:, j] for j in range(n_out)]
        self._last_action = np.int64(n_out - 1)
        self.continuous = log_std is not None
        if log_std is not None:
            assert low is not None and high is not None
            self.std = np.exp(np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)).astype(np.float32)  # (S, A)
            self.low = np.asarray(low, dtype=np.float64)
            self.half_range = (np.asarray(high, dtype=np.float64) - self.low) / 2.0

    def forward(self, obs: np.ndarray) -> np.ndarray:
        """obs (S, obs_dim) float32 -> logits or means (S, out): NumpyMLP's arithmetic, member by member
        (x @ w, + b, ReLU), one GEMV per member and layer."""
        out = np.matmul(relu_layers(obs[:, None, :], self._hidden), self._out_w, out=self._out)
        out += self._out_b
        return self._out_rows

    def sample_discrete(self, logits: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
        """Inverse-CDF draw of softmax(logits) (S, A) with one uniform per member (S,) float32: the
        arithmetic of ``NumpyActor.sample`` row by row (its threshold u * cdf[-1] is float32, the uniform
        cast to float32 first). Modifies ``logits``."""
        # searchsorted(cdf, threshold, side="right") is the count of cdf entries <= threshold. For a few
        # actions column by column (a reduction over a short axis costs an inner loop per row): the
        # same max, the same left-to-right running sum as cumsum, the same count.
        n = logits.shape[1]
        if n > 8:
            logits -= max_last(logits)[:, None]
            np.exp(logits, out=logits)
            cdf = np.add.accumulate(logits, axis=1)
            threshold = uniforms * cdf[:, -1]
            index = np.add.reduce(cdf <= threshold[:, None], axis=1)
            return np.minimum(index, self._last_action, out=index)
        if n == 1:
            return np.zeros(len(logits), dtype=np.int64)
        # Column views; every operation below is one whole-column operation (a few of them: this runs at
        # every environment step).
        columns = self._out_columns if logits is self._out_rows else [logits[:, j] for j in range(n)]
        top = np.maximum(columns[0], columns[1])
        for j in range(2, n):
            np.maximum(top, columns[j], out=top)
        logits -= top[:, None]
        np.exp(logits, out=logits)
        for j in range(1, n):
            columns[j] += columns[j - 1]
        threshold = uniforms * columns[-1]
        # The count of cdf entries <= threshold, capped at n - 1, is the count over the first n - 1 entries:
        # the running sum of non-negative terms never decreases, so cdf[n - 1] <= threshold implies every
        # entry is, and the cap takes the count n back to n - 1.
        index = (columns[0] <= threshold).astype(np.int64)
        for j in range(1, n - 1):
            index += columns[j] <= threshold
        return index

    def sample_continuous(self, means: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Pre-tanh samples u = mean + std * float32(N(0, 1) draw), (S, A) float32 (``NumpyActor``).
        Modifies ``means``."""
        means += np.multiply(self.std, noise, dtype=np.float32)
        return means

    def to_env(self, pre_tanh: np.ndarray) -> np.ndarray:
        """low + (tanh(u) + 1) * half_range in float64, (S, A): the environment's actions."""
        env_action = np.tanh(pre_tanh, dtype=np.float64)
        env_action += 1.0
        env_action *= self.half_range
        env_action += self.low
        return env_action


class _Accumulator:
    """Per-member sums of the minibatch statistics (float64, in step order, as PPOTrainer sums them) and
    each member's first non-finite step quantity (``metrics.STEP_QUANTITIES``: in step order, each step's
    policy loss, actor grad norm, critic loss, critic grad norm)."""

    def __init__(self, stack: int) -> None:
        self.sums = np.zeros((stack, len(_STAT_NAMES)))
        self.counts = np.zeros(stack, dtype=np.int64)
        self.bad_step: list[tuple[str, float] | None] = [None] * stack

    def add(self, rows: np.ndarray | None, stats: Sequence[np.ndarray], norms: tuple[np.ndarray, np.ndarray]) -> None:
        sel = slice(None) if rows is None else rows
        block = np.stack([s.astype(np.float64) for s in stats], axis=1)
        self.sums[sel] += block
        self.counts[sel] += 1
        actor_norm, critic_norm = norms
        step = np.stack([block[:, _STAT_NAMES.index(M.POLICY_LOSS)], np.asarray(actor_norm, dtype=np.float64),
                         block[:, _STAT_NAMES.index(M.CRITIC_LOSS)], np.asarray(critic_norm, dtype=np.float64)],
                        axis=1)  # columns in STEP_QUANTITIES order
        if np.isfinite(step).all():
            return
        members = range(len(self.counts)) if rows is None else rows
        for j, slot in enumerate(members):
            if self.bad_step[slot] is None:
                bad = np.flatnonzero(~np.isfinite(step[j]))
                if bad.size:
                    self.bad_step[slot] = (M.STEP_QUANTITIES[bad[0]], float(step[j, bad[0]]))


class SeedBatchTrainer:
    """S PPO learners of one configuration, trained together; one metrics row per member and update.

    ``configs``: the members' configs (PPOConfig or dicts of config names), in member order; they may
    differ only in :data:`PER_MEMBER_FIELDS`. ``env_factory(env_id)`` builds each member's training and
    evaluation environment (default: ``gym.make`` with the registered time limit). With
    ``lockstep_envs`` (default) CartPole-v1 and Acrobot-v1 members are stepped as one vectorised environment, and
    Hopper-v5 / HalfCheetah-v5 members by MuJoCo's own calls without gymnasium's per-step Python, where
    that is bit-identical to their own envs (:mod:`trainables.ppo.lockstep`). ``threads``: the BLAS threads
    of every iteration (default 1: a learner is one CPU's work, as a Tune trial of one CPU; a trial
    holding more CPUs passes their count). The numbers the tests pin down are those of 1 thread.
    """

    def __init__(self, configs: Sequence[PPOConfig | dict[str, Any]],
                 env_factory: Callable[[str], gym.Env] = make_env, *, lockstep_envs: bool = True,
                 threads: int = 1) -> None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads={threads!r} must be an integer >= 1 (BLAS threads per iteration)")
        self.threads = threads
        self.configs = check_member_configs(configs)
        self.config = self.configs[0]
        c = self.config
        envs = [env_factory(c.env_id) for _ in self.configs]
        # One evaluation env per member and evaluation episode (member s's episode k on env s * K + k), so
        # that every episode of an evaluation runs at once (see evaluate).
        eval_envs = [env_factory(c.env_id) for _ in range(len(self.configs) * c.eval_episodes)]
        check_spaces(c.env_id, envs + eval_envs)
        obs_space, act_space = envs[0].observation_space, envs[0].action_space
        self.obs_dim = int(obs_space.shape[0])
        self.continuous = isinstance(act_space, gym.spaces.Box)
        self.low: np.ndarray | None = None
        self.high: np.ndarray | None = None
        if self.continuous:
            self.act_dim = int(act_space.shape[0])
            self.low, self.high = act_space.low.astype(np.float64), act_space.high.astype(np.float64)
            self._actor_layout = Layout([self.obs_dim, c.d_model, c.d_model, c.d_model, self.act_dim],
                                        extra=self.act_dim)
            self._critic_layout = Layout([self.obs_dim, c.d_model, c.d_model, 1])
        else:  # Discrete (check_spaces)
            self.act_dim = int(act_space.n)
            self._actor_layout = Layout([self.obs_dim, *discrete_hidden(c.d_model), self.act_dim])
            self._critic_layout = Layout([self.obs_dim, *discrete_hidden(c.d_model), 1])

        self.members = [_Member(mc, self.obs_dim) for mc in self.configs]
        actor_rows, critic_rows = [], []
        for member in self.members:
            actor, critic = self._initial_networks(member.config.seed)
            extra = actor.log_std.detach().numpy() if self.continuous else None
            actor_rows.append(self._actor_layout.from_torch(actor.net, extra))
            critic_rows.append(self._critic_layout.from_torch(critic.net))
            if self.continuous:
                # The same constant the torch actor uses, in its float32 buffer.
                self._log_half_range_sum = float(actor.log_half_range_sum)
        self._actor_params = np.stack(actor_rows)
        self._critic_params = np.stack(critic_rows)
        wd = 0.01 if c.optimizer == "adamw" else 0.0  # torch's AdamW default weight decay; Adam: none
        S = len(self.members)
        self._actor_opt = StackedAdam(S, self._actor_layout.size, wd)
        self._critic_opt = StackedAdam(S, self._critic_layout.size, wd)
        self._live = list(range(S))
        self._envs = member_envs(envs, lockstep_envs)
        self._eval_envs = member_envs(eval_envs, lockstep_envs)
        self._raw = np.zeros((S, self.obs_dim))  # the running episodes' current raw observations
        for slot, member in enumerate(self.members):
            self._raw[slot] = self._start_episode(slot, member)
        self._general_rollout = False  # tests set it to check the fast rollout loop against the general one
        # Reused arrays (see stacked.Workspace): one per network for the update's forward and backward
        # passes and gradients, one for the forward passes over whole rollouts.
        self._actor_ws, self._critic_ws, self._rollout_ws = Workspace(), Workspace(), Workspace()
        self.last_timings: dict[str, float] = {}
        """Seconds of the last iteration by phase: acting, gae, update (the gradient diagnostics included),
        eval, and diagnostics (their share of the update; 0 when off), as PPOTrainer's."""
        self._diagnostics_seconds = 0.0

    def _initial_networks(self, seed: int) -> tuple[torch.nn.Module, torch.nn.Module]:
        """The torch actor and critic PPOTrainer starts from with this seed (manual_seed, then the actor,
        then the critic), built without touching the caller's torch RNG state."""
        c = self.config
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return make_networks(self.obs_dim, self.act_dim, c.d_model, self.low,
                                 self.high, c.log_std_init)

    @classmethod
    def from_seeds(cls, config: PPOConfig | dict[str, Any], seeds: Sequence[int],
                   env_factory: Callable[[str], gym.Env] = make_env, *, lockstep_envs: bool = True,
                   threads: int = 1) -> SeedBatchTrainer:
        """One member per seed, each with ``config`` otherwise."""
        base = config if isinstance(config, PPOConfig) else make_config(dict(config))
        return cls([dataclasses.replace(base, seed=int(s)) for s in seeds], env_factory,
                   lockstep_envs=lockstep_envs, threads=threads)

    # ------------------------------------------------------------------ public state
    def __len__(self) -> int:
        return len(self.members)

    @property
    def seeds(self) -> list[int]:
        """The members' seeds, in member order."""
        return [m.config.seed for m in self.members]

    @property
    def done(self) -> bool:
        """True once every member has collected ``total_steps`` or diverged."""
        return all(m.divergence is not None or m.env_steps >= m.config.total_steps for m in self.members)

    @property
    def divergence(self) -> list[Divergence | None]:
        """Each member's Divergence, or None while it trains normally."""
        return [m.divergence for m in self.members]

    @property
    def last_eval_return(self) -> list[float]:
        """Each member's latest evaluation (NaN before the first)."""
        return [m.last_eval_return for m in self.members]

    @property
    def member_env_steps(self) -> list[int]:
        """Env steps collected by each member (a stopped member's stay where it stopped)."""
        return [m.env_steps for m in self.members]

    @property
    def env_steps(self) -> int:
        """Env steps collected by each running member: all of them step in lockstep."""
        return max(m.env_steps for m in self.members)

    # ------------------------------------------------------------------ episodes
    def _start_episode(self, slot: int, member: _Member) -> np.ndarray:
        member.episode_seed = int(member.rng_env.integers(2**31 - 1))
        member.episode_actions = []
        member.episode_return = 0.0
        member.episode_length = 0
        return self._envs.reset(slot, member.episode_seed)

    def _live_members(self) -> list[_Member]:
        return [self.members[i] for i in self._live]

    def _policy(self) -> _Policy:
        weights, biases, log_std = self._actor_layout.views(self._actor_params)
        return _Policy(weights, biases, log_std, self.low, self.high)

    # ------------------------------------------------------------------ rollout
    def collect_rollout(self) -> tuple[SeedRollouts, list[list[float]]]:
        """``rollout_steps`` environment steps of every live member; returns the stored transitions and
        each member's returns of the episodes that finished."""
        c = self.config
        fast = (c.method in EVERY_STEP_METHODS and not c.normalize_observations and not c.normalize_rewards
                and not self._general_rollout)
        return self._collect_fast() if fast else self._collect_general()

    def _draws(self, members: list[_Member]) -> np.ndarray:
        """The rollout's action-sampling draws, (T, S) uniforms or (T, S, A) normals. Each step of
        PPOTrainer's rollout draws one uniform (rng.random()) or one act_dim normal vector; drawing the T
        of them at once gives the same numbers and leaves the generator in the same state."""
        T = self.config.rollout_steps
        if self.continuous:
            return np.stack([m.rng_act.standard_normal((T, self.act_dim)) for m in members], axis=1)
        # NumpyActor multiplies the float64 uniform with a float32 value: the uniform is cast first.
        return np.stack([m.rng_act.random(T) for m in members], axis=1).astype(np.float32)

    def _buffers(self, S: int) -> tuple[np.ndarray, ...]:
        T = self.config.rollout_steps
        policy_out = np.zeros((T, S, self.act_dim), dtype=np.float32)
        obs = np.zeros((T, S, self.obs_dim), dtype=np.float32)
        next_obs = np.zeros((T, S, self.obs_dim), dtype=np.float32)
        if self.continuous:
            actions = np.zeros((T, S, self.act_dim), dtype=np.float32)
        else:
            actions = np.zeros((T, S), dtype=np.int64)
        rewards = np.zeros((T, S))
        terminated = np.zeros((T, S), dtype=bool)
        episode_end = np.zeros((T, S), dtype=bool)
        return obs, next_obs, actions, rewards, terminated, episode_end, policy_out

    def _collect_fast(self) -> tuple[SeedRollouts, list[list[float]]]:
        """The rollout of the every-step methods without normalisation: every array operation serves all
        members; Python runs per member only at episode ends (and once per rollout for the action log)."""
        T = self.config.rollout_steps
        members = self._live_members()
        S = len(members)
        obs_buf, next_buf, act_buf, rew_buf, term_buf, end_buf, out_buf = self._buffers(S)
        policy, draws = self._policy(), self._draws(members)
        envs, continuous = self._envs, self.continuous
        lockstep = not isinstance(envs, GymEnvs)
        raw, raw_next = self._raw, np.empty_like(self._raw)
        episode_return = np.array([m.episode_return for m in members])
        carried = [m.episode_actions for m in members]  # the running episodes' actions so far
        finished: list[list[float]] = [[] for _ in range(S)]
        forward, sample = policy.forward, policy.sample_discrete
        logical_or = np.logical_or
        for t in range(T):
            obs = obs_buf[t]
            obs[...] = raw  # float32, as np.asarray(raw, dtype=float32) per member
            out = forward(obs)
            out_buf[t] = out  # sampling works in place on out
            if continuous:
                action = policy.sample_continuous(out, draws[t])
                act_buf[t] = action
                env_actions: Any = policy.to_env(action)
            else:
                action = sample(out, draws[t])
                act_buf[t] = action
                env_actions = action if lockstep else action.tolist()
            rewards, terminated, truncated = envs.step(env_actions, raw_next)
            rew_buf[t] = rewards
            term_buf[t] = terminated
            ended = logical_or(terminated, truncated, out=end_buf[t])
            episode_return += rewards
            if ended.any():
                for i in np.flatnonzero(ended).tolist():
                    # The final observation, not the reset one: truncation bootstraps from it (gae.py).
                    next_buf[t, i] = raw_next[i]
                    finished[i].append(float(episode_return[i]))
                    raw_next[i] = self._start_episode(i, members[i])
                    episode_return[i] = 0.0
            raw, raw_next = raw_next, raw
        self._raw = raw
        for i, m in enumerate(members):
            # The running episode's action log (replayed on restore) is rebuilt once per rollout from the
            # stored actions instead of being appended to at every step: env actions are a function of
            # the stored ones (to_env is elementwise, so the same numbers).
            ends = np.flatnonzero(end_buf[:, i])
            first = int(ends[-1]) + 1 if len(ends) else 0
            tail = act_buf[first:, i]
            actions = list(policy.to_env(tail)) if continuous else tail.tolist()
            m.episode_actions = actions if len(ends) else carried[i] + actions
            m.episode_return, m.episode_length = float(episode_return[i]), len(m.episode_actions)
            m.env_steps += T
        # A transition that did not end its episode leads to the next stored one's observation.
        follows = ~end_buf[:-1]
        next_buf[:-1][follows] = obs_buf[1:][follows]
        open_end = ~end_buf[-1]
        next_buf[-1][open_end] = raw[open_end]
        rollouts = SeedRollouts(
            np.ascontiguousarray(obs_buf.transpose(1, 0, 2)),
            np.ascontiguousarray(np.moveaxis(act_buf, 0, 1)),
            np.ascontiguousarray(rew_buf.T), np.ascontiguousarray(next_buf.transpose(1, 0, 2)),
            np.ascontiguousarray(term_buf.T), np.ascontiguousarray(end_buf.T), np.full(S, T, dtype=np.int64),
            np.ascontiguousarray(out_buf.transpose(1, 0, 2)))
        return rollouts, finished

    def _collect_general(self) -> tuple[SeedRollouts, list[list[float]]]:
        """Every method and option, member by member as PPOTrainer.collect_rollout, with one batched policy
        forward and one lockstep env step per time step."""
        c = self.config
        T = c.rollout_steps
        members = self._live_members()
        S = len(members)
        every_step = c.method in EVERY_STEP_METHODS
        obs_buf, next_buf, act_buf, rew_buf, term_buf, end_buf, out_buf = self._buffers(S)
        policy, draws = self._policy(), self._draws(members)
        lockstep = not isinstance(self._envs, GymEnvs)
        raw, raw_next = self._raw, np.empty_like(self._raw)
        stored = [0] * S
        finished: list[list[float]] = [[] for _ in range(S)]
        obs = np.zeros((S, self.obs_dim), dtype=np.float32)
        for t in range(T):
            for i, m in enumerate(members):
                obs[i] = m.normalize_obs(raw[i], update=True)
            out = policy.forward(obs)
            drawn_from = out.copy()  # sampling works in place on out
            if self.continuous:
                action = policy.sample_continuous(out, draws[t])
                env_actions: Any = policy.to_env(action)
            else:
                action = policy.sample_discrete(out, draws[t])
                env_actions = action if lockstep else action.tolist()
            rewards, terminated, truncated = self._envs.step(env_actions, raw_next)
            for i, m in enumerate(members):
                store = every_step or m.countdown == 0
                m.episode_actions.append(env_actions[i])
                reward = float(rewards[i])
                m.episode_return += reward
                m.episode_length += 1
                episode_end = bool(terminated[i] or truncated[i])
                m.pending_reward += m.reward_scaler(reward, episode_end) if m.reward_scaler else reward
                if store or episode_end:
                    n = stored[i]
                    obs_buf[n, i] = obs[i]
                    act_buf[n, i] = action[i]
                    out_buf[n, i] = drawn_from[i]
                    rew_buf[n, i] = m.pending_reward
                    term_buf[n, i] = terminated[i]
                    end_buf[n, i] = episode_end
                    m.pending_reward = 0.0
                    stored[i] = n + 1
                    if not every_step:
                        m.countdown = next_gap(m.config, m.rng_gap) - 1
                elif not every_step:
                    m.countdown -= 1
                if episode_end:
                    next_buf[stored[i] - 1, i] = m.normalize_obs(raw_next[i], update=False)
                    finished[i].append(m.episode_return)
                    m.countdown = 0  # the first step of the next episode is always stored
                    raw_next[i] = self._start_episode(i, m)
            raw, raw_next = raw_next, raw
        self._raw = raw
        lengths = np.array(stored, dtype=np.int64)
        for i, m in enumerate(members):
            n = stored[i]
            if n > 1:
                follows = ~end_buf[:n - 1, i]
                next_buf[:n - 1, i][follows] = obs_buf[1:n, i][follows]
            if n > 0 and not end_buf[n - 1, i]:
                next_buf[n - 1, i] = m.normalize_obs(raw[i], update=False)
            m.env_steps += T
        N = int(lengths.max())
        rollouts = SeedRollouts(
            np.ascontiguousarray(obs_buf[:N].transpose(1, 0, 2)),
            np.ascontiguousarray(np.moveaxis(act_buf[:N], 0, 1)),
            np.ascontiguousarray(rew_buf[:N].T), np.ascontiguousarray(next_buf[:N].transpose(1, 0, 2)),
            np.ascontiguousarray(term_buf[:N].T), np.ascontiguousarray(end_buf[:N].T), lengths,
            np.ascontiguousarray(out_buf[:N].transpose(1, 0, 2)))
        return rollouts, finished

    # ------------------------------------------------------------------ GAE
    @staticmethod
    def _rollout_forward(layout: Layout, params: np.ndarray, obs: np.ndarray, lengths: np.ndarray,
                         workspace: Workspace | None = None) -> np.ndarray:
        """The network ``params`` (S, P) on each member's stored observations obs (S, N, obs_dim) ->
        (S, N, out); rows past a member's length are 0.

        With equal lengths one stacked pass; otherwise one pass per member over its own rows: a GEMM's
        result for a row can depend on the number of rows (OpenBLAS blocks the remainder rows
        differently), and a member's padded length depends on the other members.
        """
        n_max = obs.shape[1]
        out = np.zeros((*obs.shape[:2], layout.sizes[-1]), dtype=np.float32)
        # In blocks of ROLLOUT_BLOCK rows: the layers' (S, block, width) arrays stay in the CPU's cache
        # (a whole rollout's are several MB, and every elementwise pass over them would go to memory).
        if (lengths == n_max).all():
            weights, biases, _ = layout.views(params)
            for start in range(0, n_max, ROLLOUT_BLOCK):
                rows = slice(start, start + ROLLOUT_BLOCK)
                out[:, rows] = mlp_forward(weights, biases, obs[:, rows], workspace=workspace)[0]
            return out
        for i, n in enumerate(lengths.tolist()):
            weights, biases, _ = layout.views(params[i:i + 1])
            for start in range(0, n, ROLLOUT_BLOCK):
                rows = slice(start, min(start + ROLLOUT_BLOCK, n))
                out[i, rows] = mlp_forward(weights, biases, obs[i:i + 1, rows])[0][0]
        return out

    def _actor_log_prob(self, params: np.ndarray, obs: np.ndarray, actions: np.ndarray,
                        squash: np.ndarray | None, lengths: np.ndarray) -> np.ndarray:
        """log pi(a | s) of the stored actions, (S, N) float32, for the members whose actor is ``params``."""
        out = self._rollout_forward(self._actor_layout, params, obs, lengths, self._rollout_ws)
        return self._head_log_prob(params, out, actions, squash)

    def _head_log_prob(self, params: np.ndarray, out: np.ndarray, actions: np.ndarray,
                       squash: np.ndarray | None) -> np.ndarray:
        """log pi(a | s), (S, N) float32, from the actor's outputs ``out`` (S, N, out) (logits or means)
        of the members whose actor is ``params`` (the continuous head's log-std is a parameter)."""
        if self.continuous:
            assert squash is not None
            log_std = self._actor_layout.views(params)[2]
            return TanhGaussianHead.log_prob(out, log_std, actions, squash, self._log_half_range_sum)
        return CategoricalHead.log_prob(out, actions)

    def prepare_batch(self, rollouts: SeedRollouts) -> tuple[SeedBatch, list[dict[str, float]]]:
        """Old log-probs from the actor outputs the actions were drawn from, one batched pass for values,
        then GAE on each member's full rollout.

        Returns the update arrays and each member's pre-update rollout metrics (explained variance when
        not degenerate, value bias, return mean; the squashed entropy of a continuous policy).
        """
        members = self._live_members()
        squash = TanhGaussianHead.squash_term(rollouts.actions) if self.continuous else None
        # The acting forward already gave each stored transition's logits or means (the parameters do not
        # change during a rollout): the same values as a batched forward up to rounding (a one-row GEMV
        # against a many-row GEMM), so a second actor pass over the rollout is not needed.
        old_log_prob = self._head_log_prob(self._actor_params, rollouts.policy_out, rollouts.actions, squash)
        values = self._rollout_forward(self._critic_layout, self._critic_params, rollouts.obs,
                                       rollouts.lengths, self._rollout_ws)[..., 0].astype(np.float64)
        cw, cb, _ = self._critic_layout.views(self._critic_params)
        # V of the next observation is V of the next stored observation, except at an episode end (the
        # final observation) and after the rollout's last transition: only those rows need a forward.
        next_values = np.zeros_like(values)
        next_values[:, :-1] = values[:, 1:]
        advantages = np.zeros(values.shape, dtype=np.float32)
        returns = np.zeros(values.shape, dtype=np.float32)
        stats: list[dict[str, float]] = []
        for i, m in enumerate(members):
            n = int(rollouts.lengths[i])
            ends = rollouts.episode_end[i, :n]
            rows = np.flatnonzero(ends)
            if n > 0 and not ends[n - 1]:
                rows = np.append(rows, n - 1)
            if len(rows):
                slot_w = [w[i:i + 1] for w in cw]
                slot_b = [b[i:i + 1] for b in cb]
                next_values[i, rows] = mlp_forward(slot_w, slot_b, rollouts.next_obs[i:i + 1, rows])[0][0, :, 0]
            # truncation_bootstrap False: a time-limit end counts as a termination (the notebooks' way).
            terminated = rollouts.terminated[i, :n] if m.config.truncation_bootstrap else ends
            gae = compute_gae(rollouts.rewards[i, :n], values[i, :n], next_values[i, :n], terminated, ends,
                              m.config.gamma, m.config.gae_lambda)
            advantages[i, :n] = normalize(gae.advantages).astype(np.float32)
            returns[i, :n] = gae.returns.astype(np.float32)
            stats.append(self._rollout_stats(gae.returns, values[i, :n],
                                             old_log_prob[i, :n] if self.continuous else None))
        batch = SeedBatch(rollouts.obs, rollouts.actions, old_log_prob, advantages, returns, squash)
        return batch, stats

    @staticmethod
    def _rollout_stats(returns: np.ndarray, values: np.ndarray, old_log_prob: np.ndarray | None) -> dict[str, float]:
        """``metrics.rollout_metrics`` (explained_variance when not degenerate, value_bias, return_mean;
        PPOTrainer's definition) of returns and values (N,) float64; and the squashed entropy -mean(old
        log-prob) of a continuous policy."""
        out = M.rollout_metrics(returns, values)
        if old_log_prob is not None:
            out[M.ENTROPY_SQUASHED] = -float(old_log_prob.astype(np.float64).mean())
        return out

    def update_indices(self, lengths: np.ndarray) -> list[np.ndarray]:
        """Each member's indices of the transitions that enter this update's gradient steps
        (``config.update_indices`` with the member's update stream)."""
        return [update_indices(m.config, n, m.rng_update) for m, n in zip(self._live_members(), lengths.tolist())]

    def _schedule(self, n: int) -> list[tuple[int, int]]:
        """(start, size) of each minibatch of an epoch over n permuted indices (``config.minibatch_bounds``)."""
        return [(start, stop - start) for start, stop in minibatch_bounds(self.config, n)]

    # ------------------------------------------------------------------ update
    def update(self, batch: SeedBatch, indices: list[np.ndarray], lengths: np.ndarray
               ) -> tuple[list[dict[str, float]], list[tuple[str, float] | None]]:
        """The PPO update of every live member on its ``batch[indices]``: clipped surrogate plus entropy
        bonus for the actor, value MSE for the critic, separate optimizers and gradient clips. ``lengths``
        (S,): each member's stored transitions (kl_after averages over them).

        Returns each member's update metrics (the minibatch means, kl_after, kept_transitions: those any
        epoch trained on, gradient diagnostics) and its first non-finite gradient norm (name, value) or
        None.
        """
        c = self.config
        members = self._live_members()
        S = len(members)
        coefs = [m.coefficients() for m in members]
        ent = np.array([[e] for e, _ in coefs])
        lr_factor = np.array([f for _, f in coefs])
        hyper = _Hyper(
            clip=np.array([[m.config.clip_coef] for m in members]),
            ent=ent,
            actor_lr=np.array([m.config.actor_lr for m in members]) * lr_factor,
            critic_lr=np.array([m.config.critic_lr for m in members]) * lr_factor,
            actor_max_norm=np.array([float(m.config.actor_max_grad_norm) for m in members]),
            critic_max_norm=np.array([float(m.config.critic_max_grad_norm) for m in members]))
        acc = _Accumulator(S)
        diagnostics: list[dict[str, float]] = [{} for _ in range(S)]
        self._diagnostics_seconds = 0.0
        row_index = np.arange(S)[:, None]
        used = np.zeros(batch.advantages.shape, dtype=bool)  # the transitions any epoch trained on
        for epoch in range(c.update_epochs):
            orders = [epoch_order(m.config, idx, m.rng_update) for m, idx in zip(members, indices)]
            width = max(len(o) for o in orders)
            order = np.zeros((S, width), dtype=np.int64)
            for i, o in enumerate(orders):
                order[i, :len(o)] = o
                used[i, o] = True
            # One gather per epoch; every minibatch is then a contiguous slice of it.
            data = SeedBatch(*(None if a is None else a[row_index, order] for a in batch))
            schedules = [self._schedule(len(o)) for o in orders]
            steps = _group_steps(schedules)
            if epoch == 0 and c.gradient_diagnostics and members[0].updates % c.gradient_diagnostics_every == 0:
                start_time = time.perf_counter()
                diagnostics = self._gradient_diagnostics(batch, orders, data, steps, schedules, hyper)
                self._diagnostics_seconds = time.perf_counter() - start_time
            for rows, start, size in steps:
                self._train_step(rows, data, start, size, hyper, acc)
        rows_out = []
        kl_after = self._kl_after(batch, lengths)
        for i in range(S):
            means = acc.sums[i] / acc.counts[i]
            row = {name: float(v) for name, v in zip(_STAT_NAMES, means)}
            row[M.KL_AFTER] = float(kl_after[i])
            row[M.KEPT_TRANSITIONS] = float(used[i].sum())
            row.update(diagnostics[i])
            rows_out.append(row)
        return rows_out, acc.bad_step

    def _train_step(self, rows: np.ndarray | None, data: SeedBatch, start: int, size: int, hyper: _Hyper,
                    acc: _Accumulator) -> None:
        """One actor and one critic gradient step of the members ``rows`` (all live ones when None) on the
        minibatch data[:, start:start + size]."""
        sel: Any = slice(None) if rows is None else rows
        mb = slice(start, start + size)
        obs = data.obs[sel, mb]
        if rows is None:
            actor_params, critic_params = self._actor_params, self._critic_params
        else:
            actor_params, critic_params = self._actor_params[rows], self._critic_params[rows]
        actor_grad = self._actor_ws.get("grad", actor_params.shape, actor_params.dtype)
        stats = self._policy_gradient(actor_params, actor_grad, obs, data, sel, mb, hyper.clip[sel],
                                      hyper.ent[sel])
        actor_norm = clip_grad_norm(actor_grad, hyper.actor_max_norm[sel])
        self._actor_opt.step(actor_params, actor_grad, hyper.actor_lr[sel], rows)

        cw, cb, _ = self._critic_layout.views(critic_params)
        critic_grad = self._critic_ws.get("grad", critic_params.shape, critic_params.dtype)
        gw, gb, _ = self._critic_layout.views(critic_grad)
        values, cache = mlp_forward(cw, cb, obs, keep=True, workspace=self._critic_ws)
        critic_loss, d_values = value_loss_grad(values[..., 0], data.returns[sel, mb])
        assert cache is not None
        mlp_backward(cw, cache, d_values[..., None], gw, gb, self._critic_ws)
        critic_norm = clip_grad_norm(critic_grad, hyper.critic_max_norm[sel])
        self._critic_opt.step(critic_params, critic_grad, hyper.critic_lr[sel], rows)
        if rows is not None:
            self._actor_params[rows] = actor_params
            self._critic_params[rows] = critic_params
        acc.add(rows, (stats.kl, stats.entropy, critic_loss, stats.policy_loss, stats.clip_fraction),
                (actor_norm, critic_norm))

    def _policy_gradient(self, params: np.ndarray, grad: np.ndarray, obs: np.ndarray, data: SeedBatch, sel: Any,
                         mb: slice, clip: np.ndarray, ent: np.ndarray) -> Any:
        """Writes d (policy_loss - ent * entropy) / d actor parameters into ``grad`` (rows of ``params``);
        returns the minibatch statistics."""
        weights, biases, log_std = self._actor_layout.views(params)
        gw, gb, g_log_std = self._actor_layout.views(grad)
        out, cache = mlp_forward(weights, biases, obs, keep=True, workspace=self._actor_ws)
        assert cache is not None
        if self.continuous:
            assert data.squash is not None and g_log_std is not None
            stats, d_out, d_log_std = TanhGaussianHead.loss_grad(
                out, log_std, data.actions[sel, mb], data.squash[sel, mb], self._log_half_range_sum,
                data.old_log_prob[sel, mb], data.advantages[sel, mb], clip, ent)
            g_log_std[...] = d_log_std
        else:
            stats, d_out = CategoricalHead.loss_grad(out, data.actions[sel, mb], data.old_log_prob[sel, mb],
                                                     data.advantages[sel, mb], clip, ent)
        mlp_backward(weights, cache, d_out, gw, gb, self._actor_ws)
        return stats

    def _gradient_diagnostics(self, batch: SeedBatch, orders: list[np.ndarray], data: SeedBatch,
                              steps: list[tuple[np.ndarray | None, int, int]],
                              schedules: list[list[tuple[int, int]]], hyper: _Hyper) -> list[dict[str, float]]:
        """docs/metrics.md's gradient diagnostics of each member at the pre-update parameters, on the first
        epoch's transitions (``orders``, gathered as ``data``): the policy-loss gradient (no entropy bonus)
        of every minibatch, the same on the blocks of those transitions in rollout order cut at the same
        sizes (the gradient of all of them follows from the minibatches, ``diagnostics.full_gradient``, as
        PPOTrainer computes it), and the per-transition gradients' lag cosines in factored form."""
        S = self._actor_params.shape[0]
        members = self._live_members()
        times = [np.sort(o) for o in orders]
        in_time = np.zeros((S, max(len(t) for t in times)), dtype=np.int64)
        for i, t in enumerate(times):
            in_time[i, :len(t)] = t
        row_index = np.arange(S)[:, None]
        data_t = SeedBatch(*(None if a is None else a[row_index, in_time] for a in batch))
        grads = self._step_gradients(data, steps, hyper)
        blocks = self._step_gradients(data_t, steps, hyper)
        out = []
        for slot in range(S):
            sizes = np.array([size for _, size in schedules[slot]], dtype=np.float64)
            stats = gradient_noise_stats(np.stack(grads[slot]), sizes, np.stack(blocks[slot]), sizes)
            dots, norms_sq = self._transition_dots(slot, data_t, len(times[slot]), hyper)
            pairs = transition_pairs(times[slot], members[slot].config.seed, members[slot].env_steps)
            stats.update(transition_cosines(pairs, dots, norms_sq))
            out.append(stats)
        return out

    def _step_gradients(self, data: SeedBatch, steps: list[tuple[np.ndarray | None, int, int]],
                        hyper: _Hyper) -> list[list[np.ndarray]]:
        """Per member, the policy-loss gradient (float64, no entropy bonus) of each of its minibatches
        ``steps`` of ``data``, at the current parameters."""
        S = self._actor_params.shape[0]
        grads: list[list[np.ndarray]] = [[] for _ in range(S)]
        for rows, start, size in steps:
            sel: Any = slice(None) if rows is None else rows
            params = self._actor_params if rows is None else self._actor_params[rows]
            grad = np.empty_like(params)
            obs = data.obs[sel, slice(start, start + size)]
            self._policy_gradient(params, grad, obs, data, sel, slice(start, start + size), hyper.clip[sel],
                                  np.zeros_like(hyper.ent[sel]))
            for j, slot in enumerate(range(S) if rows is None else rows.tolist()):
                grads[slot].append(grad[j].astype(np.float64))
        return grads

    def _transition_dots(self, slot: int, data: SeedBatch, m: int, hyper: _Hyper
                         ) -> tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], np.ndarray]:
        """(dots(i, j), squared norms (m,)) of member ``slot``'s per-transition policy-loss gradients on
        its first m rows of ``data``, without forming them (``diagnostics.factored_dots``): each layer's
        input and output gradient from one forward and one backward pass, and the continuous policy's
        per-row log-std gradient. Every row's gradient carries the same factor -1/m of the mean, which no
        cosine sees."""
        params = self._actor_params[slot:slot + 1]
        weights, biases, log_std = self._actor_layout.views(params)
        rows = slice(0, m)
        obs = data.obs[slot:slot + 1, rows]
        out, cache = mlp_forward(weights, biases, obs, keep=True)
        assert cache is not None
        clip = hyper.clip[slot:slot + 1]
        actions, old, adv = data.actions[slot:slot + 1, rows], data.old_log_prob[slot:slot + 1, rows], \
            data.advantages[slot:slot + 1, rows]
        extra = None
        if self.continuous:
            assert data.squash is not None and log_std is not None
            squash = data.squash[slot:slot + 1, rows]
            _, d_out, _ = TanhGaussianHead.loss_grad(out, log_std, actions, squash, self._log_half_range_sum, old,
                                                     adv, clip, np.zeros((1, 1)))
            gaussian, _, _, q = TanhGaussianHead._gaussian(out, log_std, actions)
            d_log_prob = surrogate_grad(gaussian - squash - self._log_half_range_sum, old, adv, clip)[1]
            inside = (log_std >= LOG_STD_MIN) & (log_std <= LOG_STD_MAX)
            extra = (d_log_prob[..., None] * (q - 1.0) * inside[:, None, :])[0]
        else:
            _, d_out = CategoricalHead.loss_grad(out, actions, old, adv, clip, np.zeros((1, 1)))
        factors = [(x[0], d[0]) for x, d in zip(cache.inputs, mlp_deltas(weights, cache, d_out))]
        return factored_dots(factors, extra)

    def _kl_after(self, batch: SeedBatch, lengths: np.ndarray) -> np.ndarray:
        """k3 estimate mean((r - 1) - log r) of KL(old || new) over each member's N stored transitions
        after the update, (S,) float64 (computed as expm1(log r) - log r, exact where r ~ 1)."""
        new = self._actor_log_prob(self._actor_params, batch.obs, batch.actions, batch.squash, lengths)
        log_ratio = (new - batch.old_log_prob).astype(np.float64)
        k3 = np.expm1(log_ratio) - log_ratio
        return np.array([k3[i, :n].mean() for i, n in enumerate(lengths.tolist())])

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, slots: Sequence[int] | None = None) -> dict[int, float]:
        """Mean return of ``eval_episodes`` deterministic episodes (argmax, or tanh of the mean) of the
        live members ``slots`` (all when None); returns {slot: mean}.

        Member s's episode k is reset with seed EVAL_SEED_OFFSET + 1000 * seed + k, as PPOTrainer's;
        observation statistics are frozen. Every episode of every member runs at once, episode k of member
        s on its own evaluation env s * K + k (K = eval_episodes; a lockstep layer steps them all as one),
        each step one forward of all of them. The episodes are independent (each env is reset with its
        episode's seed, the policy is fixed), so the returns are those of the members' episodes run one
        after another, in episode order, and their means the same numbers.
        """
        c = self.config
        members = self._live_members()
        S, K = len(members), c.eval_episodes
        slots = list(range(S)) if slots is None else list(slots)
        policy = self._policy()
        envs = self._eval_envs
        lockstep = not isinstance(envs, GymEnvs)
        normalized = c.normalize_observations
        n = S * K  # episode j = s * K + k
        raw, raw_next = np.zeros((n, self.obs_dim)), np.zeros((n, self.obs_dim))
        running = np.zeros(n, dtype=bool)
        for i in slots:
            for k in range(K):
                raw[i * K + k] = envs.reset(i * K + k, EVAL_SEED_OFFSET + 1000 * members[i].config.seed + k)
                running[i * K + k] = True
        episode_returns = np.zeros(n)
        totals = np.zeros(n)  # only the running episodes' entries are read
        active = np.flatnonzero(running).tolist()
        forward = self._episodes_forward(policy, S, K)
        obs = np.zeros((S, K, 1, self.obs_dim), dtype=np.float32)
        obs_rows = obs.reshape(n, self.obs_dim)
        while active:
            if normalized:
                for j in active:
                    obs_rows[j] = members[j // K].normalize_obs(raw[j], update=False)
            else:
                obs_rows[...] = raw
            out = forward(obs)
            if self.continuous:
                env_actions: Any = policy.to_env(out)
            else:
                action = out.argmax(axis=1)
                env_actions = action if lockstep else action.tolist()
            rewards, terminated, truncated = envs.step(env_actions, raw_next, active)
            totals += rewards
            raw, raw_next = raw_next, raw
            ended = np.logical_or(terminated, truncated)
            ended &= running
            if ended.any():
                for j in np.flatnonzero(ended).tolist():
                    episode_returns[j] = totals[j]
                    running[j] = False
                active = np.flatnonzero(running).tolist()
        return {i: float(np.mean([float(r) for r in episode_returns[i * K:(i + 1) * K]])) for i in slots}

    @staticmethod
    def _episodes_forward(policy: _Policy, S: int, K: int) -> Callable[[np.ndarray], np.ndarray]:
        """The acting policy's forward for K observations per member, obs (S, K, 1, obs_dim) float32 ->
        (S * K, out): each observation is one (1, obs_dim) row against its member's layers, as in
        ``_Policy.forward`` (numpy computes a one-row product as a matrix-vector product, a several-row one
        as a matrix product, whose sums may round differently; one row each keeps the numbers)."""
        hidden = [(w[:, None], b[:, None], np.empty((S, K, 1, w.shape[2]), dtype=np.float32))
                  for w, b, _ in policy._hidden]
        out_w, out_b = policy._out_w[:, None], policy._out_b[:, None]
        out = np.empty((S, K, 1, out_w.shape[3]), dtype=np.float32)
        rows = out.reshape(S * K, out_w.shape[3])

        def forward(obs: np.ndarray) -> np.ndarray:
            np.add(np.matmul(relu_layers(obs, hidden), out_w, out=out), out_b, out=out)
            return rows

        return forward

    # ------------------------------------------------------------------ one iteration
    def train_iteration(self) -> list[dict[str, float] | None]:
        """One rollout, update and (when due) evaluation of every running member.

        Returns one row per member, in member order (docs/metrics.md's contract), or None for a member
        that had stopped (diverged) before this iteration.
        """
        if self.done:
            raise RuntimeError(f"training is complete: every member reached total_steps="
                               f"{self.config.total_steps} or diverged")
        # ``threads`` BLAS threads (default 1: a learner is one CPU's work, as a Tune trial), whatever the
        # caller's thread settings. Overflow to inf or NaN is handled as divergence, not warned about.
        with _blas_controller().limit(limits=self.threads, user_api="blas"), np.errstate(all="ignore"):
            return self._train_iteration()

    def _train_iteration(self) -> list[dict[str, float] | None]:
        c = self.config
        members = self._live_members()
        t0 = time.perf_counter()
        steps_before = members[0].env_steps
        rollouts, finished = self.collect_rollout()
        t1 = time.perf_counter()
        batch, rollout_stats = self.prepare_batch(rollouts)
        indices = self.update_indices(rollouts.lengths)
        t2 = time.perf_counter()
        update_stats, bad_norms = self.update(batch, indices, rollouts.lengths)
        t3 = time.perf_counter()
        rows: list[dict[str, float]] = []
        stopped: list[int] = []
        for i, m in enumerate(members):
            m.updates += 1
            row: dict[str, float] = {M.ENV_STEPS: float(m.env_steps)}
            if finished[i]:
                row[M.TRAIN_RETURN] = float(np.mean(finished[i]))
            row.update(update_stats[i])
            row.update(rollout_stats[i])
            if not self.continuous:
                row[M.ENTROPY_SQUASHED] = row[M.ENTROPY]  # the categorical policy is the one that acts
            divergence = _first_non_finite(row, bad_norms[i])
            if divergence is not None:
                m.divergence = Divergence(m.updates, m.env_steps, *divergence)
                stopped.append(i)
            rows.append(row)
        due = evaluation_due(c, members[0].updates, steps_before, members[0].env_steps)
        evaluated = [i for i in range(len(members)) if i not in stopped] if due else []
        if evaluated:
            for i, value in self.evaluate(evaluated).items():
                members[i].last_eval_return = value
                rows[i][M.EVAL_RETURN] = value
                if not math.isfinite(value) and members[i].divergence is None:
                    members[i].divergence = Divergence(members[i].updates, members[i].env_steps, M.EVAL_RETURN,
                                                       value)
                    stopped.append(i)
        t4 = time.perf_counter()
        self.last_timings = {"acting": t1 - t0, "gae": t2 - t1, "update": t3 - t2, "eval": t4 - t3,
                             "diagnostics": self._diagnostics_seconds}  # part of "update", as PPOTrainer's
        sps = c.rollout_steps / (t4 - t0)
        out: list[dict[str, float] | None] = [None] * len(self.members)
        for i, row in enumerate(rows):
            row[M.SPS] = sps
            out[self._live[i]] = M.ordered_row(row)  # a key that is no metric name is an error
        if stopped:
            self._stop(sorted(set(stopped)))
        return out

    # ------------------------------------------------------------------ stopping members
    def _member_arrays(self, slot: int) -> dict[str, Any]:
        """Copies of one live member's parameters and optimizer state."""
        return {
            "actor": self._actor_params[slot].copy(), "critic": self._critic_params[slot].copy(),
            "actor_opt": _opt_state(self._actor_opt, slot), "critic_opt": _opt_state(self._critic_opt, slot),
        }

    def _stop(self, slots: list[int]) -> None:
        """Take the live members ``slots`` out of the stacks, keeping their final arrays."""
        for slot in slots:
            self.members[self._live[slot]].frozen = self._member_arrays(slot)
        keep = [s for s in range(len(self._live)) if s not in set(slots)]
        self._keep(keep)

    def _keep(self, keep: list[int]) -> None:
        self._actor_params = self._actor_params[keep]
        self._critic_params = self._critic_params[keep]
        self._actor_opt.keep(np.array(keep, dtype=np.int64))
        self._critic_opt.keep(np.array(keep, dtype=np.int64))
        self._envs.keep(keep)
        K = self.config.eval_episodes
        self._eval_envs.keep([s * K + k for s in keep for k in range(K)])
        self._raw = self._raw[keep]
        self._live = [self._live[s] for s in keep]

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue all S learners exactly: per member its parameters, optimizer
        state, RNG states, counters, normaliser statistics, the running episode (reset seed and actions,
        replayed on restore as PPOTrainer does) and its divergence. Plain numpy and Python values."""
        slot_of = {member: slot for slot, member in enumerate(self._live)}
        members = []
        for index, m in enumerate(self.members):
            arrays = self._member_arrays(slot_of[index]) if index in slot_of else m.frozen
            raw = self._raw[slot_of[index]].copy() if index in slot_of else None
            members.append({
                **arrays,
                "rng": {name: getattr(m, name).bit_generator.state
                        for name in ("rng_act", "rng_update", "rng_gap", "rng_env")},
                "counters": {"env_steps": m.env_steps, "updates": m.updates,
                             "last_eval_return": m.last_eval_return, "countdown": m.countdown,
                             "pending_reward": m.pending_reward},
                "episode": {"seed": m.episode_seed, "actions": list(m.episode_actions),
                            "return": m.episode_return, "length": m.episode_length, "raw_obs": raw},
                "obs_norm": m.obs_norm.stats.state_dict() if m.obs_norm else None,
                "reward_scaler": m.reward_scaler.state_dict() if m.reward_scaler else None,
                "divergence": dataclasses.asdict(m.divergence) if m.divergence else None,
            })
        return {"configs": [c.to_dict() for c in self.configs], "members": members}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a ``state_dict()``; the trainer must have been built with the same member configs."""
        saved = [make_config(c) for c in state["configs"]]
        if saved != list(self.configs):
            diffs = {i: {k: (v, getattr(mine, k)) for k, v in s.to_dict().items() if getattr(mine, k) != v}
                     for i, (s, mine) in enumerate(zip(saved, self.configs))}
            raise ValueError(f"state was saved with different member configs (member: {{field: (saved, "
                             f"current)}}): {diffs if len(saved) == len(self.configs) else len(saved)}")
        if len(self._live) != len(self.members):
            raise RuntimeError("load_state_dict needs a freshly built trainer (no member stopped yet)")
        for m, s in zip(self.members, state["members"]):
            for name, rng_state in s["rng"].items():
                getattr(m, name).bit_generator.state = rng_state
            counters = s["counters"]
            m.env_steps, m.updates = int(counters["env_steps"]), int(counters["updates"])
            m.last_eval_return = float(counters["last_eval_return"])
            m.countdown, m.pending_reward = int(counters["countdown"]), float(counters["pending_reward"])
            if m.obs_norm is not None:
                m.obs_norm.stats.load_state_dict(s["obs_norm"])
            if m.reward_scaler is not None:
                m.reward_scaler.load_state_dict(s["reward_scaler"])
            m.divergence = Divergence(**s["divergence"]) if s["divergence"] else None
            m.frozen = None
        self._actor_params = np.stack([s["actor"] for s in state["members"]]).astype(np.float32)
        self._critic_params = np.stack([s["critic"] for s in state["members"]]).astype(np.float32)
        for opt, key in ((self._actor_opt, "actor_opt"), (self._critic_opt, "critic_opt")):
            opt.exp_avg = np.stack([s[key]["exp_avg"] for s in state["members"]])
            opt.exp_avg_sq = np.stack([s[key]["exp_avg_sq"] for s in state["members"]])
            opt.steps = np.array([s[key]["steps"] for s in state["members"]], dtype=np.int64)
        # The running episode of every member, a stopped one's too (it is never stepped again, but the
        # next state_dict() must hold what this one held).
        for m, s in zip(self.members, state["members"]):
            episode = s["episode"]
            m.episode_seed = int(episode["seed"])
            m.episode_actions = list(episode["actions"])
            m.episode_return = float(episode["return"])
            m.episode_length = int(episode["length"])
        stopped = [i for i, m in enumerate(self.members) if m.divergence is not None]
        if stopped:
            self._stop(stopped)
        for slot, index in enumerate(self._live):  # only the live members' environments are stepped on
            m, episode = self.members[index], state["members"][index]["episode"]
            raw = self._envs.replay(slot, m.episode_seed, episode["actions"])
            if episode["raw_obs"] is not None and not np.allclose(raw, episode["raw_obs"], atol=1e-6):
                warnings.warn(f"{self.config.env_id}: replaying member {index}'s running episode did not "
                              "reproduce its observation; training continues from the replayed state",
                              stacklevel=2)
            self._raw[slot] = raw

    @classmethod
    def from_state(cls, state: dict[str, Any], env_factory: Callable[[str], gym.Env] = make_env, *,
                   lockstep_envs: bool = True, threads: int = 1) -> SeedBatchTrainer:
        """A trainer rebuilt from a ``state_dict()``."""
        trainer = cls([make_config(c) for c in state["configs"]], env_factory, lockstep_envs=lockstep_envs,
                      threads=threads)
        trainer.load_state_dict(state)
        return trainer

    def close(self) -> None:
        self._envs.close()
        self._eval_envs.close()


class _Hyper(NamedTuple):
    """The live members' per-member settings of one update: clip (S, 1), ent (S, 1) (entropy
    coefficient now), actor_lr and critic_lr (S,) (with the annealing factor), gradient-norm clips (S,)."""

    clip: np.ndarray
    ent: np.ndarray
    actor_lr: np.ndarray
    critic_lr: np.ndarray
    actor_max_norm: np.ndarray
    critic_max_norm: np.ndarray


def _group_steps(schedules: list[list[tuple[int, int]]]) -> list[tuple[np.ndarray | None, int, int]]:
    """The epoch's gradient steps as (members, start, size): (None, start, size) for all members when
    their schedules agree (every method but Methods 1/2), else per step index the groups of members
    whose minibatch there has the same start and size."""
    if all(s == schedules[0] for s in schedules):
        return [(None, start, size) for start, size in schedules[0]]
    steps: list[tuple[np.ndarray | None, int, int]] = []
    for j in range(max(len(s) for s in schedules)):
        groups: dict[tuple[int, int], list[int]] = defaultdict(list)
        for slot, schedule in enumerate(schedules):
            if j < len(schedule):
                groups[schedule[j]].append(slot)
        for (start, size), slots in sorted(groups.items()):
            steps.append((np.array(slots, dtype=np.int64), start, size))
    return steps


def _opt_state(opt: StackedAdam, slot: int) -> dict[str, Any]:
    return {"exp_avg": opt.exp_avg[slot].copy(), "exp_avg_sq": opt.exp_avg_sq[slot].copy(),
            "steps": int(opt.steps[slot])}


def _first_non_finite(row: dict[str, float], bad_step: tuple[str, float] | None) -> tuple[str, float] | None:
    """The first non-finite quantity of an update in PPOTrainer's order (``metrics.STEP_QUANTITIES``):
    the optimizer steps in the order they ran, then the row's metrics in METRIC_NAMES order."""
    if bad_step is not None:
        return bad_step
    for name in M.METRIC_NAMES:
        value = row.get(name)
        if value is not None and not math.isfinite(value):
            return name, value
    return None
