"""Declared equivalence margins of the threshold analysis, and the per-environment facts they need.

A margin is the largest change of a metric that does not matter, declared before the runs: seed noise
never enters it (noise widens a confidence interval and leads to "inconclusive", never to "agrees").
The defaults are justified in docs/analysis.md; a study overrides any of them with
``"threshold": {"margins": {...}}`` in its search-space file, read by :meth:`Margins.from_dict`.

Two facts per environment turn the declared rules into numbers: the return of a uniformly random
policy (the floor the return margin is measured from) and the number of action dimensions (the
entropy margin is per dimension). :data:`ENV_FACTS` holds the five studied environments, measured once
by ``benchmarks/random_returns.py`` with :func:`measure_random_return`; any other environment (or one
made with a study's ``env_kwargs`` / ``env_module``) is measured the same way when :func:`env_facts` is
asked for it. A third fact, the return range the ceiling guard needs, is the study's declared
``"return_range"``, the table's, or the cap ``trainables.envs.return_cap`` infers (docs/analysis.md).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from records import names
from trainables.ppo.config import closest_hint
from trainables.ppo.metrics import (
    CRITIC_LOSS, ENTROPY, EVAL_RETURN, EXPLAINED_VARIANCE, KL, STABILITY_METRICS, VALUE_BIAS,
)


class MarginError(ValueError):
    """A margin that cannot be used (unknown key, bad value); the one-line message says what is allowed."""


RANDOM_EPISODES = 100
"""Episodes of uniformly random actions behind every random-policy return."""
RANDOM_SEED = 0
"""Seed of those episodes: episode i resets with seed RANDOM_SEED + i, the action space is seeded with it."""


@dataclass(frozen=True)
class EnvFacts:
    """What the margins need to know about an environment."""

    random_return: float
    """Mean episode return of uniformly random actions (RANDOM_EPISODES seeded episodes)."""
    action_dims: int
    """Action dimensions: 1 for a discrete action space, the Box's size for a continuous one."""
    source: str = "table"
    """``table`` (ENV_FACTS, measured once by benchmarks/random_returns.py) or ``measured`` (at report time)."""
    return_range: tuple[float, float] | None = None
    """(lowest, highest) episode return the environment allows, where it has a hard bound that trained
    seeds reach (CartPole-v1's 500-step cap): the final-return criterion then guards against seeds at
    the bound hiding a collapse rate (docs/analysis.md, "Ceilings"). None: no such bound."""
    range_source: str = ""
    """Where return_range comes from: ``table`` (ENV_FACTS), ``declared`` (the study's
    ``"return_range"``), ``inferred: ...`` (trainables.envs.return_cap); without a range, why none is
    known (``no per-step reward bound is known for ...``)."""

    def __post_init__(self) -> None:
        if not math.isfinite(self.random_return):
            raise MarginError(f"EnvFacts.random_return must be finite, got {self.random_return}")
        if self.return_range is not None:
            low, high = self.return_range
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise MarginError(f"EnvFacts.return_range must be (low, high) with low < high, got "
                                  f"{self.return_range}")
        if self.action_dims < 1:
            raise MarginError(f"EnvFacts.action_dims must be >= 1, got {self.action_dims}")


@dataclass(frozen=True)
class RandomReturn:
    """One measurement of a random policy's return (what benchmarks/random_returns.py prints)."""

    env_id: str
    """The gymnasium id, made with ``gymnasium.make`` (its registered time limit)."""
    mean: float
    """Mean episode return."""
    sd: float
    """Across-episode SD of the return (ddof=1)."""
    mean_length: float
    """Mean episode length in steps."""
    episodes: int
    """Episodes measured."""
    seed: int
    """Seed of the first episode."""
    action_dims: int
    """Action dimensions (1 if discrete)."""


def measure_random_return(env_id: str, episodes: int = RANDOM_EPISODES, seed: int = RANDOM_SEED,
                          env_kwargs: Mapping[str, Any] | None = None, env_module: str | None = None) -> RandomReturn:
    """Mean return of uniformly random actions over ``episodes`` seeded episodes of
    ``gymnasium.make(env_id, **env_kwargs)`` (after importing ``env_module``, as the trials do).

    Episode i resets with ``seed + i``; the action space is seeded once with ``seed`` and sampled with
    ``action_space.sample()`` (uniform over a Discrete space or a bounded Box). Episodes end at
    termination or at the time limit, as in training and evaluation.
    """
    import gymnasium as gym  # here, not at import: the analysis itself needs no environment

    from trainables.envs import make_env

    if episodes < 2:
        raise MarginError(f"measure_random_return needs episodes >= 2, got {episodes}")
    try:
        env = make_env(env_id, env_kwargs, env_module)
    except (ValueError, ImportError, gym.error.Error) as exc:
        raise MarginError(f"cannot make environment {env_id!r} to measure its random-policy return: {exc}") \
            from exc
    try:
        space = env.action_space
        if isinstance(space, gym.spaces.Discrete):
            dims = 1
        elif isinstance(space, gym.spaces.Box):
            dims = int(np.prod(space.shape))
        else:
            raise MarginError(f"env {env_id!r}: action space {space} is neither Discrete nor Box")
        space.seed(seed)
        returns, lengths = [], []
        for i in range(episodes):
            env.reset(seed=seed + i)
            total, steps, done = 0.0, 0, False
            while not done:
                _, reward, terminated, truncated, _ = env.step(space.sample())
                total += float(reward)
                steps += 1
                done = terminated or truncated
            returns.append(total)
            lengths.append(steps)
    finally:
        env.close()
    r = np.asarray(returns)
    return RandomReturn(env_id, float(r.mean()), float(r.std(ddof=1)), float(np.mean(lengths)), episodes,
                        seed, dims)


ENV_FACTS: Mapping[str, EnvFacts] = {
    # Measured with benchmarks/random_returns.py (measure_random_return: RANDOM_EPISODES = 100 episodes,
    # reset seeds 0-99, uniformly random actions, gymnasium.make with its registered time limit;
    # gymnasium 1.4, mujoco 4.0, box2d). Mean return (SD across episodes, standard error; mean length):
    # return_range: the bounds the reward structure allows (CartPole: +1 per step up to the 500-step
    # limit; Acrobot: -1 per step up to its 500-step limit, 0 at best). The other three have shaping or
    # velocity terms: no per-step reward bound, no return range.
    "CartPole-v1": EnvFacts(23.68, 1, return_range=(0.0, 500.0), range_source="table"),   # SD 12.26, SE 1.23; 23.7 steps
    "Acrobot-v1": EnvFacts(-497.08, 1, return_range=(-500.0, 0.0), range_source="table"),  # SD 19.18, SE 1.92; 497.1 steps
    "LunarLander-v3": EnvFacts(-191.96, 1),   # SD 115.13, SE 11.51; 90.0 steps
    "HalfCheetah-v5": EnvFacts(-282.49, 6),   # SD 72.63, SE 7.26; 1000 steps (time limit only)
    "Hopper-v5": EnvFacts(16.67, 3),          # SD 17.69, SE 1.77; 22.0 steps
}
"""Random-policy return and action dimensions of the five studied environments."""


PARAM_RETURN_RANGE = names.PARAM_RETURN_RANGE  # the record layer's name, kept here for the analysis's callers


def env_facts(env_id: str, env_kwargs: Mapping[str, Any] | None = None, env_module: str | None = None,
              return_range: tuple[float, float] | Sequence[float] | None = None) -> EnvFacts:
    """The facts of ``env_id`` as a study makes it (``env_kwargs``, ``env_module``).

    Random return and action dimensions: the table's for a table environment made without env_kwargs or
    env_module, else measured now with :func:`measure_random_return` (seconds). Return range: the
    declared ``return_range`` if given, else the table's (same condition), else the cap
    ``trainables.envs.return_cap`` infers (a time limit x a bounded per-step reward), else none (with
    why in ``range_source``; the analysis then warns and guards when every seed of a p ends at the same
    best value).
    """
    plain = not env_kwargs and not env_module
    if plain and env_id in ENV_FACTS:
        facts = ENV_FACTS[env_id]
    else:
        measured = measure_random_return(env_id, env_kwargs=env_kwargs, env_module=env_module)
        facts = EnvFacts(measured.mean, measured.action_dims, source="measured")
    if return_range is not None:
        low, high = (float(v) for v in return_range)
        return dataclasses.replace(facts, return_range=(low, high), range_source="declared")
    if plain and env_id in ENV_FACTS:
        return facts
    from trainables.envs import return_cap

    try:
        cap = return_cap(env_id, env_kwargs, env_module)
    except (ValueError, ImportError) as exc:
        return dataclasses.replace(facts, return_range=None, range_source=f"no cap inferred ({exc})")
    if cap.known:
        return dataclasses.replace(facts, return_range=(cap.low, cap.high), range_source=cap.why)
    return dataclasses.replace(facts, return_range=None, range_source=cap.why)


LOG_LEVEL_METRICS: tuple[str, ...] = (CRITIC_LOSS,)
"""Metrics whose level is compared as a log ratio of per-seed levels (scale-free, positive quantities)."""
RATIO_LEVEL_METRICS: tuple[str, ...] = (KL,)
"""Metrics whose level is compared as the ratio of arithmetic seed means (Fieller): positive in truth,
but a per-seed estimate can average at or below 0, which a log cannot hold."""
FACTOR_METRICS: tuple[str, ...] = (*RATIO_LEVEL_METRICS, *LOG_LEVEL_METRICS)
"""Metrics whose level margin is a factor (either way)."""
LEVEL_METRICS: tuple[str, ...] = tuple(m for m in STABILITY_METRICS if m != EVAL_RETURN)
"""The five non-return stability metrics (level and variability criteria)."""


@dataclass(frozen=True)
class Margins:
    """Declared material margins of the six stability metrics (defaults: docs/analysis.md says why).

    Every margin is a declared number or a declared rule on the baseline's own level (never on seed
    noise). Field names are the metric names, plus ``variability`` and ``value_bias_fallback``.
    """

    eval_return: float = 0.10
    """Largest tolerated drop of final return, as a fraction of the baseline's gap over a random policy."""
    kl: float = 1.5
    """Largest tolerated factor between per-seed ``kl`` levels, either way (log ratio within +-log 1.5)."""
    critic_loss: float = 1.5
    """Largest tolerated factor between per-seed ``critic_loss`` levels, either way."""
    entropy: float = 0.05
    """Largest tolerated ``entropy`` level change in nats per action dimension (discrete: 1 dimension)."""
    explained_variance: float = 0.1
    """Largest tolerated ``explained_variance`` level change (absolute)."""
    value_bias: float = 0.05
    """Largest tolerated ``value_bias`` level change, as a fraction of the baseline's mean |return_mean|."""
    value_bias_fallback: float | None = None
    """Absolute ``value_bias`` margin used when a baseline run lacks ``return_mean`` (None: insufficient)."""
    variability: float = 1.25
    """Largest tolerated factor by which a metric's update-to-update variability may grow."""
    resolution: float = 0.1
    """Below this fraction of a margin, spread is not trusted: each side's across-seed SD is at least
    resolution x the criterion's margin, and a seed's update-to-update noise at least resolution x the
    metric's level margin (in the metric's units), so zero spread is never read as certainty and a
    constant series is a value, equal to any series whose noise is below that floor."""

    def __post_init__(self) -> None:
        for name in _FIELDS:
            value = getattr(self, name)
            if name == "value_bias_fallback" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise MarginError(f"margin {name!r} must be a finite number, got {value!r}")
            low, high, allowed = _ALLOWED[name]
            if not (low < value < high):
                raise MarginError(f"margin {name!r} = {value!r} is out of range: {allowed}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str) -> Margins:
        """Margins from a study file's ``"margins"`` dict; unknown keys and bad values raise MarginError.

        ``where`` names the place in the file for the message (e.g. ``"hopper.py: threshold.margins"``).
        """
        if not isinstance(d, Mapping):
            raise MarginError(f"{where}: margins must be a dict of metric name -> margin, got "
                              f"{type(d).__name__}")
        for key in d:
            if key not in _FIELDS:
                raise MarginError(f"{where}: unknown margin {key!r}"
                                  f"{closest_hint(str(key), list(_FIELDS), 'valid margins are')}")
        try:
            return cls(**{k: (float(v) if isinstance(v, int) and not isinstance(v, bool) else v)
                          for k, v in d.items()})
        except MarginError as exc:
            raise MarginError(f"{where}: {exc}") from None

    def to_dict(self) -> dict[str, float | None]:
        """The margins as a plain dict (field name -> value), as from_dict reads them."""
        return dataclasses.asdict(self)

    # -- the numbers the criteria use --------------------------------------------------------------

    def return_margin(self, baseline_final: float, random_return: float) -> float:
        """Tolerated drop of final return: eval_return x (baseline final - random); NaN if the gap is <= 0."""
        gap = baseline_final - random_return
        return self.eval_return * gap if gap > 0 else math.nan

    def level_margin(self, metric: str, facts: EnvFacts, return_scale: float | None) -> float:
        """Level margin of a non-return metric, on the scale its criterion compares.

        kl, critic_loss: log(factor) on the log (ratio) scale; entropy: per-dimension margin x action_dims;
        explained_variance: absolute; value_bias: fraction x ``return_scale`` (the baseline's mean
        |return_mean| over the window), or value_bias_fallback when return_scale is None (NaN if none).
        """
        if metric in FACTOR_METRICS:
            return math.log(getattr(self, metric))
        if metric == ENTROPY:
            return self.entropy * facts.action_dims
        if metric == EXPLAINED_VARIANCE:
            return self.explained_variance
        if metric == VALUE_BIAS:
            if return_scale is not None:
                return self.value_bias * return_scale
            return self.value_bias_fallback if self.value_bias_fallback is not None else math.nan
        raise MarginError(f"no level margin for metric {metric!r}; level metrics are {', '.join(LEVEL_METRICS)}")

    def raw_level_margin(self, metric: str, facts: EnvFacts, return_scale: float | None,
                         baseline_level: float) -> float:
        """The level margin in the metric's own units (what the variability floor is a fraction of):
        the level margin for additive metrics; (factor - 1) x the baseline's mean level for kl and
        critic_loss (NaN when that level is not positive)."""
        if metric in FACTOR_METRICS:
            return (getattr(self, metric) - 1.0) * baseline_level if baseline_level > 0 else math.nan
        return self.level_margin(metric, facts, return_scale)

    @property
    def variability_margin(self) -> float:
        """log(variability): the largest tolerated log ratio of per-seed variabilities."""
        return math.log(self.variability)


_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Margins))
_ALLOWED: dict[str, tuple[float, float, str]] = {
    "eval_return": (0.0, 1.0, "a fraction of the baseline's gap over random, strictly between 0 and 1"),
    "kl": (1.0, math.inf, "a factor > 1"),
    "critic_loss": (1.0, math.inf, "a factor > 1"),
    "entropy": (0.0, math.inf, "nats per action dimension, > 0"),
    "explained_variance": (0.0, 2.0, "an absolute change, > 0 and < 2"),
    "value_bias": (0.0, math.inf, "a fraction of the baseline's mean |return_mean|, > 0"),
    "value_bias_fallback": (0.0, math.inf, "an absolute value-bias margin > 0, or None"),
    "variability": (1.0, math.inf, "a factor > 1"),
    "resolution": (0.0, 1.0, "a fraction of each margin, strictly between 0 and 1"),
}
