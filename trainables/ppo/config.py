"""The PPO core's configuration: one frozen dataclass, validated on construction.

Field names are the project's config names (docs/metrics.md, "Config names"): the same key is used in
search-space files, Tune param spaces and MLflow params. Build it with ``PPOConfig(**params)`` or
:func:`make_config` so that a stray key fails loudly instead of being ignored.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, get_args, get_origin, get_type_hints

import numpy as np

METHODS: tuple[str, ...] = ("vanilla", "subsample", "steps_matched", "resampled", "skip_k", "random_skip_k")
P_METHODS: tuple[str, ...] = ("subsample", "steps_matched", "resampled")
"""The methods whose ``subsample_fraction`` p is a setting (docs/metrics.md, "Config names")."""
EVERY_STEP_METHODS: tuple[str, ...] = ("vanilla", "subsample", "steps_matched", "resampled")
"""The methods that store every environment step of a rollout (Methods 1 and 2 skip steps)."""
OPTIMIZERS: tuple[str, ...] = ("adam", "adamw")
LOG_STD_RANGE: tuple[float, float] = (-2.0, 2.0)
"""Where the continuous actor clamps its log-std (the author's code; ``networks.LOG_STD_MIN``/``MAX``): an
initial value outside it would sit in the clamp's flat part, where its gradient is 0."""


def check_fraction(p: object) -> float:
    """p as a float, or ConfigError unless it is a number in (0, 1]: the one place the range is checked."""
    if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 < p <= 1.0:
        raise ConfigError(f"subsample_fraction={p!r} must be in (0, 1] (1 keeps every transition)")
    return float(p)


def default_method(p: float) -> str:
    """The method a fraction implies when none is named: ``vanilla`` for p = 1, else ``subsample``."""
    return "vanilla" if float(p) == 1.0 else "subsample"


def kept_count(p: float, n: int) -> int:
    """floor(p * n): the transitions Method 3 keeps of a rollout of n (paper, Algorithm 1, line 6)."""
    return int(math.floor(p * n))


class ConfigError(ValueError):
    """A configuration value or key that the PPO core cannot accept; the message says what to change."""


@dataclass(frozen=True)
class PPOConfig:
    """Every setting of one PPO run. Defaults are the paper's CartPole-v1 column (vanilla PPO)."""

    env_id: str = "CartPole-v1"
    """Gymnasium environment id, e.g. ``CartPole-v1`` or ``Hopper-v5``."""

    method: Literal["vanilla", "subsample", "steps_matched", "resampled", "skip_k", "random_skip_k"] = "vanilla"
    """Training variant: ``vanilla`` PPO, ``subsample`` (paper's Method 3), ``steps_matched`` (every
    transition, as many optimizer steps as Method 3 at p), ``resampled`` (Method 3's minibatches, a fresh
    floor(p * T) draw from all T every epoch), ``skip_k`` (Method 1) or ``random_skip_k`` (Method 2); see
    docs/metrics.md."""

    subsample_fraction: float = 1.0
    """p: fraction of each rollout's transitions that enter the gradient update (Method 3; for
    ``steps_matched`` it sets the number of optimizer steps, for ``resampled`` the size of each epoch's
    fresh draw), in (0, 1]."""

    skip_k: int = 3
    """K: store every K-th transition (Method 1) or gaps of K or K+1 (Method 2); at least 1. The
    author's notebooks use 3."""

    rollout_steps: int = 1400
    """T: environment steps collected per update (for every method, so env-step budgets compare)."""

    minibatch_size: int = 96
    """Transitions per gradient step; the last minibatch of an epoch may be smaller."""

    update_epochs: int = 1
    """Passes over the kept transitions per update."""

    clip_coef: float = 0.2
    """PPO clip range epsilon of the probability ratio."""

    ent_coef: float = 0.01
    """Entropy bonus coefficient at the start of training (beta_0)."""

    ent_coef_end: float | None = None
    """Entropy coefficient at the end of training, reached linearly in env steps; None keeps it constant."""

    actor_lr: float = 3e-4
    """Learning rate of the actor's optimizer."""

    critic_lr: float = 5e-4
    """Learning rate of the critic's optimizer."""

    optimizer: Literal["adam", "adamw"] = "adamw"
    """``adam`` or ``adamw`` (torch defaults otherwise, as in the author's code)."""

    gamma: float = 0.99
    """Discount factor, in [0, 1]."""

    gae_lambda: float = 0.98
    """GAE lambda, in [0, 1]."""

    actor_max_grad_norm: float = 1.0
    """Gradient-norm clip of the actor; 0 disables it."""

    critic_max_grad_norm: float = 1.0
    """Gradient-norm clip of the critic; 0 disables it."""

    d_model: int = 128
    """Hidden width. Continuous: every hidden layer. Discrete: the middle layer, outer layers d_model/2
    (128 gives the author's 64-128-64)."""

    total_steps: int = 500_000
    """Training budget in environment steps."""

    eval_interval: int = 10_000
    """Evaluate every this many environment steps (and after the first and the last update)."""

    eval_episodes: int = 5
    """Deterministic episodes per evaluation, on a separately seeded evaluation environment."""

    seed: int = 0
    """Seed of networks, environments, action sampling and subsampling."""

    device: str = "cpu"
    """Torch device of the update (``cpu`` or ``cuda``); acting always runs on the CPU."""

    mixed_precision: bool = False
    """fp16 autocast with separate gradient scalers for actor and critic; needs a CUDA device."""

    normalize_observations: bool = False
    """Running mean/std observation normalisation (not in the paper; used by the opt-in presets)."""

    normalize_rewards: bool = False
    """Scale rewards by a running std of the discounted return (not in the paper; opt-in presets)."""

    anneal_lr: bool = False
    """Decay both learning rates linearly to zero over training (not in the paper; opt-in presets)."""

    log_std_init: float = -0.5
    """Initial state-independent log-std of the continuous actor (author's code: -0.5, clamped to [-2, 2])."""

    truncation_bootstrap: bool = True
    """GAE bootstraps from the final observation at a time-limit truncation (correct); False treats a
    truncation as a termination, as the author's notebooks do."""

    gradient_diagnostics: bool = False
    """Log the gradient diagnostics every update (docs/metrics.md): noise scales from random minibatches
    and from time blocks, the design effect, lag cosines of per-transition gradients; they cost three
    extra backward passes (benchmarks/README.md), so off by default."""

    gradient_diagnostics_every: int = 1
    """With ``gradient_diagnostics`` on, diagnose every k-th update only (updates 1, k + 1, 2k + 1, ...;
    the others log no diagnostics), which divides their cost by k; 1: every update."""

    def __post_init__(self) -> None:
        _validate(self)

    # Derived values are properties, not fields: nothing to fill in later, nothing to get out of step.
    @property
    def kept_per_update(self) -> int:
        """Transitions of each epoch of an update: floor(p * T) for ``subsample`` (Method 3) and
        ``resampled`` (a fresh draw each epoch, so over the epochs more of the T enter), T for ``vanilla``
        and ``steps_matched``; for Methods 1/2 the stored count varies per rollout, and this is its lower
        bound (T // K, or T // (K + 1) for random gaps)."""
        if self.method in ("subsample", "resampled"):
            return kept_count(self.subsample_fraction, self.rollout_steps)
        if self.method == "skip_k":
            return self.rollout_steps // self.skip_k
        if self.method == "random_skip_k":
            return self.rollout_steps // (self.skip_k + 1)
        return self.rollout_steps

    @property
    def minibatches_per_epoch(self) -> int | None:
        """Optimizer steps per epoch: ceil(floor(p * T) / minibatch_size) for ``subsample``, ``resampled``
        and ``steps_matched`` (the control takes Method 3's step count on all T transitions), ceil(T /
        minibatch_size) for ``vanilla``; None for Methods 1/2, whose stored count varies per rollout.
        The count of :func:`minibatch_bounds` of an update's kept transitions."""
        if self.method not in EVERY_STEP_METHODS:
            return None
        return len(minibatch_bounds(self, self.kept_per_update))

    @property
    def num_updates(self) -> int:
        """Updates needed to reach ``total_steps``."""
        return math.ceil(self.total_steps / self.rollout_steps)

    def coefficients(self, env_steps: int) -> tuple[float, float]:
        """(entropy coefficient, learning-rate factor) after ``env_steps`` of training: the entropy
        coefficient moves linearly from ``ent_coef`` to ``ent_coef_end`` (when set) over ``total_steps``,
        and with ``anneal_lr`` the learning rates fall linearly to 0."""
        progress = min(1.0, env_steps / self.total_steps)
        ent = self.ent_coef
        if self.ent_coef_end is not None:
            ent += (self.ent_coef_end - self.ent_coef) * progress
        return ent, (max(0.0, 1.0 - progress) if self.anneal_lr else 1.0)

    def to_dict(self) -> dict[str, Any]:
        """All fields as plain values (for JSON, Tune and MLflow params)."""
        return dataclasses.asdict(self)


def config_keys() -> tuple[str, ...]:
    """The valid config names."""
    return tuple(f.name for f in dataclasses.fields(PPOConfig))


def closest_hint(word: str, choices: tuple[str, ...] | list[str], fallback: str = "valid keys are") -> str:
    """"; did you mean 'x'?" for the closest of ``choices``, else "; <fallback>: a, b, c"."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.5)
    return f"; did you mean '{close[0]}'?" if close else f"; {fallback}: {', '.join(choices)}"


def check_keys(params: dict[str, Any]) -> None:
    """Raise ConfigError naming the closest valid key for every unknown key in ``params``."""
    valid = config_keys()
    for key in params:
        if key not in valid:
            raise ConfigError(f"unknown config key '{key}'{closest_hint(key, valid)}")


def make_config(params: dict[str, Any]) -> PPOConfig:
    """``PPOConfig(**params)`` with a ConfigError (closest valid key) instead of a TypeError."""
    check_keys(params)
    return PPOConfig(**params)


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    # bool is an int subclass: True must not pass as the number 1.
    return isinstance(value, (int, float)) and not isinstance(value, bool)


_KINDS: dict[str, tuple[Callable[[object], bool], str]] = {
    "bool": (lambda v: isinstance(v, bool), "true or false (a bool; JSON true/false, Python True/False)"),
    "int": (_is_int, "an integer"),
    "float": (lambda v: _is_number(v) and math.isfinite(v), "a finite number"),
    "optional_float": (lambda v: v is None or (_is_number(v) and math.isfinite(v)), "None or a finite number"),
    "str": (lambda v: isinstance(v, str), "a string"),
}
"""Each field kind's type check and how the error says what is allowed."""


@functools.cache
def field_kind(name: str) -> str:
    """The kind of config field ``name``: ``bool``, ``int``, ``float``, ``optional_float`` or ``str`` (a
    ``Literal`` of strings is ``str``), from the field's annotation."""
    hint = get_type_hints(PPOConfig)[name]
    if hint in (bool, int, float, str):
        return hint.__name__
    if get_origin(hint) is Literal and all(isinstance(a, str) for a in get_args(hint)):
        return "str"
    if set(get_args(hint)) == {float, type(None)}:
        return "optional_float"
    raise TypeError(f"config field {name!r} has an annotation without a kind: {hint!r}")


def _check_types(c: PPOConfig) -> None:
    """ConfigError naming the first field whose value has the wrong type, the value and what is allowed:
    bool fields take real bools (the string "false" is truthy), numeric fields numbers that are not bools,
    str fields strings. The range checks after it may then compare and do arithmetic safely."""
    for f in dataclasses.fields(c):
        value = getattr(c, f.name)
        check, allowed = _KINDS[field_kind(f.name)]
        _require(check(value), f"{f.name}={value!r} ({type(value).__name__}) is not allowed: {f.name} must "
                               f"be {allowed}")


def _validate(c: PPOConfig) -> None:
    _check_types(c)
    _require(c.method in METHODS, f"method={c.method!r} is not one of {', '.join(METHODS)}")
    _require(
        c.optimizer in OPTIMIZERS, f"optimizer={c.optimizer!r} is not one of {', '.join(OPTIMIZERS)}"
    )
    _require(bool(c.env_id), "env_id='' must name a gymnasium environment, e.g. 'CartPole-v1'")
    check_fraction(c.subsample_fraction)
    _require(
        c.method in P_METHODS or c.method == "vanilla" or c.subsample_fraction == 1.0,
        f"subsample_fraction={c.subsample_fraction} only applies to method "
        f"{', '.join(repr(m) for m in P_METHODS[:-1])} or {P_METHODS[-1]!r}; method={c.method!r} needs "
        "subsample_fraction=1.0",
    )
    _require(
        c.method != "vanilla" or c.subsample_fraction == 1.0,
        f"method='vanilla' keeps every transition; for subsample_fraction={c.subsample_fraction} "
        "use method='subsample'",
    )
    for name in ("skip_k", "rollout_steps", "minibatch_size", "update_epochs", "d_model",
                 "total_steps", "eval_interval", "eval_episodes", "gradient_diagnostics_every"):
        value = getattr(c, name)
        _require(value >= 1, f"{name}={value!r} must be an integer >= 1")
    for name in ("actor_lr", "critic_lr", "clip_coef", "ent_coef", "actor_max_grad_norm",
                 "critic_max_grad_norm"):
        value = getattr(c, name)
        _require(value >= 0, f"{name}={value!r} must be a finite number >= 0")
    _require(c.actor_lr > 0 and c.critic_lr > 0,
             f"learning rates must be > 0 (actor_lr={c.actor_lr}, critic_lr={c.critic_lr})")
    _require(c.ent_coef_end is None or c.ent_coef_end >= 0,
             f"ent_coef_end={c.ent_coef_end!r} must be None (constant) or a number >= 0")
    low, high = LOG_STD_RANGE
    _require(low <= c.log_std_init <= high,
             f"log_std_init={c.log_std_init!r} must be in [{low:g}, {high:g}], where the actor clamps its "
             "log-std (outside it the clamp's gradient is 0 and the log-std never moves)")
    # numpy's SeedSequence, which every RNG stream of a run is spawned from, takes no negative seed.
    _require(c.seed >= 0, f"seed={c.seed} must be an integer >= 0")
    _require(0.0 <= c.gamma <= 1.0, f"gamma={c.gamma} must be in [0, 1]")
    _require(0.0 <= c.gae_lambda <= 1.0, f"gae_lambda={c.gae_lambda} must be in [0, 1]")
    _require(c.d_model >= 2, f"d_model={c.d_model} must be >= 2")
    _require(c.device == "cpu" or c.device.startswith("cuda"),
             f"device={c.device!r} must be 'cpu' or 'cuda[:N]'")
    _require(not c.mixed_precision or c.device.startswith("cuda"),
             "mixed_precision=True needs device='cuda' (fp16 autocast is GPU only, as in the paper)")
    if c.method in P_METHODS:
        # For steps_matched floor(p * T) sets the step count, so it must fill at least one minibatch too.
        kept = kept_count(c.subsample_fraction, c.rollout_steps)
        _require(
            kept >= c.minibatch_size,
            f"floor(subsample_fraction * rollout_steps) = floor({c.subsample_fraction} * "
            f"{c.rollout_steps}) = {kept} is smaller than minibatch_size={c.minibatch_size}; "
            f"raise subsample_fraction to at least {c.minibatch_size / c.rollout_steps:.4f} "
            "or lower minibatch_size",
        )
    else:
        _require(
            c.kept_per_update >= c.minibatch_size,
            f"method={c.method!r} keeps about {c.kept_per_update} of rollout_steps={c.rollout_steps} "
            f"transitions, fewer than minibatch_size={c.minibatch_size}; raise rollout_steps or lower "
            "minibatch_size",
        )


# -- the rules both learners follow (PPOTrainer and the seed-batched SeedBatchTrainer) ----------------------
# One definition each, so that the learners cannot drift apart: the seed-batched learner's numbers are the
# torch trainer's up to float rounding (tests/test_batched_vs_torch.py), and every RNG call here is the one
# both made before, in the same order, so every stream stays where it was.

def minibatch_bounds(config: PPOConfig, count: int) -> list[tuple[int, int]]:
    """(start, stop) of each minibatch of an epoch over a permutation of ``count`` kept transitions.

    ``steps_matched`` (the control for Method 3): every transition, but as many steps per epoch as Method 3
    takes at the same p, n = ceil(floor(p * count) / minibatch_size), in n contiguous minibatches whose
    sizes differ by at most one, the first count % n one larger (as ``numpy.array_split``; docs/metrics.md).
    Every other method: slices of ``minibatch_size``, the last may be smaller.
    """
    if config.method == "steps_matched":
        steps = math.ceil(kept_count(config.subsample_fraction, count) / config.minibatch_size)
        size, larger = divmod(count, steps)
        sizes = [size + 1] * larger + [size] * (steps - larger)
        stops = list(itertools.accumulate(sizes))
        return list(zip([0, *stops[:-1]], stops))
    mb = config.minibatch_size
    return [(start, min(start + mb, count)) for start in range(0, count, mb)]


def update_indices(config: PPOConfig, n: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted indices (int64) of the transitions of a rollout of ``n`` stored ones that may enter this
    update.

    Method 3 (paper, Algorithm 1, line 6): after GAE on the full rollout, floor(p * n) indices drawn
    uniformly without replacement with ``rng`` (the update stream), once per update; every epoch reuses
    this subset. Every other method keeps all n and draws nothing here (``resampled`` draws its subset in
    every epoch, :func:`epoch_order`).
    """
    if config.method == "subsample":
        return _draw(config, np.arange(n), rng)
    return np.arange(n)


def _draw(config: PPOConfig, indices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """floor(p * len(indices)) of ``indices``, drawn uniformly without replacement, in their order."""
    keep = kept_count(config.subsample_fraction, len(indices))
    return indices[np.sort(rng.choice(len(indices), size=keep, replace=False))]


def epoch_order(config: PPOConfig, indices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The transitions of one epoch, in minibatch order: a permutation of ``indices`` (those of
    :func:`update_indices`) drawn with ``rng`` (the update stream), split by :func:`minibatch_bounds`.

    ``resampled`` (the control for data reuse across epochs): first a fresh floor(p * n) of the n indices,
    drawn as Method 3 draws its subset (the same calls: ``rng.choice`` without replacement, sorted), then
    the permutation of that draw; so with one epoch it makes exactly Method 3's draws, and with several
    every epoch sees another subset of the same size.
    """
    if config.method == "resampled":
        indices = _draw(config, indices, rng)
    return rng.permutation(indices)


def next_gap(config: PPOConfig, rng: np.random.Generator) -> int:
    """Steps from one stored transition to the next: K (Method 1), or K / K+1 for Method 2 (paper: epsilon
    ~ N(0, 1), k' = k if epsilon > 0 else k + 1, one ``rng.standard_normal()`` per gap). Method 1 draws
    nothing."""
    k = config.skip_k
    if config.method == "random_skip_k":
        return k if rng.standard_normal() > 0 else k + 1
    return k


def evaluation_due(config: PPOConfig, updates: int, steps_before: int, env_steps: int) -> bool:
    """Whether the update that took env steps from ``steps_before`` to ``env_steps`` (``updates`` run
    so far, this one included) is followed by an evaluation: after the first update, whenever a multiple
    of ``eval_interval`` was crossed, and once the budget is spent (so every run ends with one)."""
    return (updates == 1 or env_steps >= config.total_steps
            or env_steps // config.eval_interval > steps_before // config.eval_interval)
