"""A trial's params -> the PPO configs of its seeds. Ray-free: the Tune trainable and the study use it.

A trial's params (the dict at the Tune boundary) are flat config names (docs/metrics.md) plus these
trial-level keys (``TRIAL_KEYS``):

- ``preset``: ``paper`` (default) or ``tuned``: the base settings for ``env_id`` (``None``: the
  PPOConfig defaults are the base, for an environment without a preset);
- ``settings_p``: the p whose preset column and per-p settings apply (default: the trial's own p). The
  threshold stage sets 1.0 so that every p runs the baseline's settings and only p changes; the paper's
  MuJoCo table changes epochs, d_model and clip with p, a confound, kept as an explicit option;
- ``per_p``: ``{"<p>": {key: value}}``: settings chosen per p (the tune stage's best), applied over the
  preset for ``settings_p``;
- ``seeds``: the seeds a seed-batched trial trains (default: the single ``seed``);
- ``report_every_steps``: env steps per Tune report, rounded up to whole PPO updates (0: every update);
- ``stop_on_divergence``: end the whole trial when one of its seeds diverges (the tune stage: a config
  that diverges is the worst score, and the rest of its seeds are not worth the compute);
- ``env_kwargs``: keyword arguments of ``gymnasium.make`` (``max_episode_steps`` included), and
  ``env_module``: a module (dotted name or ``.py`` path) that registers the environment, imported before
  every ``gymnasium.make`` (``trainables.envs``); both absent for a registered environment as it is;
- ``cell``: config names set together by a grid cell (``{"subsample_fraction": 0.75, "method":
  "steps_matched"}``), merged into the trial's config names; a Tune grid over cells runs exactly the
  listed combinations instead of a cross product.

Resolution order, later wins: preset(env_id, settings_p, method), then per_p[settings_p], then the
trial's own config names; ``subsample_fraction`` and ``method`` are the trial's (the method follows p when
none is named, with or without a preset).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from trainables.ppo.config import ConfigError, PPOConfig, check_fraction, default_method, make_config
from trainables.ppo.presets import PAPER_ENVS, PRESETS

TRIAL_KEYS: tuple[str, ...] = ("preset", "settings_p", "per_p", "seeds", "report_every_steps",
                               "stop_on_divergence", "cell", "env_kwargs", "env_module")
"""Trial params that are not PPOConfig fields."""

# The layout of a trial's Tune results and checkpoints (written by trainables.tune_trainable, read by the
# study's MLflow logging), Ray-free so that readers need not import Ray.
HISTORY = "history"
"""Result key: per seed, the rows of every update since the previous report, oldest first."""
DIVERGENCE = "divergence"
"""Result key: per seed that diverged, where (``trainables.ppo.metrics.Divergence`` as a dict)."""
SCORE = "score"
"""Result key: the trial's score for ASHA and the searcher (seed-mean eval_return; -inf if a seed diverged)."""
STATE_FILE = "ppo_state.pt"
"""Checkpoint file: the learner's state."""
HISTORY_FILE = "history.pkl"
"""Checkpoint file: every row each seed trained up to the checkpoint (a list per seed, in seed order)."""


def p_key(p: float) -> str:
    """The one text form of a fraction p (``per_p`` keys, MLflow tags and params): 0.75 -> "0.75", 1.0 -> "1"."""
    return f"{float(p):g}"


def updates_per_report(report_every_steps: int, rollout_steps: int) -> int:
    """PPO updates per Tune iteration: ``report_every_steps`` rounded up to whole rollouts, at least 1."""
    return max(1, math.ceil(report_every_steps / rollout_steps))


@dataclass(frozen=True)
class TrialSettings:
    """The trial-level keys of a trial's params, with their defaults."""

    preset: str | None = "paper"
    """Base settings family (``paper``, ``tuned``) or None."""
    settings_p: float | None = None
    """The p whose preset column and per-p settings apply (None: the trial's own p)."""
    per_p: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Settings per p, keyed by :func:`p_key`."""
    seeds: tuple[int, ...] = ()
    """Seeds of a seed-batched trial (empty: the config's single ``seed``)."""
    report_every_steps: int = 0
    """Env steps per Tune report (0: every update)."""
    stop_on_divergence: bool = False
    """End the trial when any of its seeds diverges."""
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    """Keyword arguments of ``gymnasium.make``."""
    env_module: str | None = None
    """The module that registers the environment (None: none)."""

    def env_factory(self) -> Any:
        """The learners' env_factory for these settings; None for a registered environment as it is."""
        if not self.env_kwargs and not self.env_module:
            return None
        from trainables.envs import env_factory

        return env_factory(self.env_kwargs, self.env_module)


def split_params(params: Mapping[str, Any]) -> tuple[dict[str, Any], TrialSettings]:
    """(the config names of ``params``, its trial-level settings); checks the trial-level values."""
    config = {k: v for k, v in params.items() if k not in TRIAL_KEYS}
    cell = params.get("cell") or {}
    if not isinstance(cell, Mapping):
        raise ConfigError(f"cell={cell!r} must be a dict of config names")
    config.update(cell)
    preset = params.get("preset", "paper")
    if preset is not None and preset not in PRESETS:
        raise ConfigError(f"preset={preset!r} is not one of {', '.join(sorted(PRESETS))} or None")
    settings_p = params.get("settings_p")
    seeds = params.get("seeds") or ()
    if isinstance(seeds, (str, bytes)) or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise ConfigError(f"seeds={seeds!r} must be a list of integers")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds={list(seeds)} has duplicates")
    if seeds and "seed" in config:
        raise ConfigError(f"give either seed={config['seed']!r} or seeds={list(seeds)}, not both")
    env_kwargs = params.get("env_kwargs") or {}
    if not isinstance(env_kwargs, Mapping) or not all(isinstance(k, str) for k in env_kwargs):
        raise ConfigError(f"env_kwargs={env_kwargs!r} must be a dict of gymnasium.make keyword arguments")
    env_module = params.get("env_module")
    if env_module is not None and (not isinstance(env_module, str) or not env_module):
        raise ConfigError(f"env_module={env_module!r} must be a module name or a .py path")
    settings = TrialSettings(
        env_kwargs=dict(env_kwargs), env_module=env_module,
        preset=preset,
        settings_p=None if settings_p is None else check_fraction(settings_p),
        per_p=dict(params.get("per_p") or {}),
        seeds=tuple(seeds),
        report_every_steps=int(params.get("report_every_steps", 0)),
        stop_on_divergence=bool(params.get("stop_on_divergence", False)),
    )
    return config, settings


def resolve_config(params: Mapping[str, Any], seed: int | None = None) -> PPOConfig:
    """The full PPOConfig of a trial (of its seed ``seed`` for a seed-batched trial).

    Raises ConfigError naming the closest valid key for an unknown key (``make_config`` checks the
    merged settings, per-p settings included) and ValueError for an environment without the preset.
    """
    config, settings = split_params(params)
    env_id = config.get("env_id", PPOConfig.env_id)
    p = check_fraction(config.get("subsample_fraction", 1.0))
    method = config.get("method") or default_method(p)
    column = p if settings.settings_p is None else settings.settings_p
    if settings.preset is None:
        resolved: dict[str, Any] = {}
    elif env_id not in PAPER_ENVS:
        raise ValueError(f"preset={settings.preset!r} has no settings for env '{env_id}' (it has "
                         f"{', '.join(PAPER_ENVS)}); use preset=None and give the settings")
    else:
        resolved = PRESETS[settings.preset](env_id, column, method)
    resolved.update(settings.per_p.get(p_key(column), {}))
    resolved.update(config)
    resolved.update(subsample_fraction=p, method=method)
    if seed is not None:
        resolved["seed"] = seed
    elif settings.seeds:
        resolved["seed"] = settings.seeds[0]
    return make_config(resolved)


def trial_configs(params: Mapping[str, Any]) -> list[PPOConfig]:
    """One PPOConfig per seed of the trial, in seed order (one for a single-seed trial)."""
    _, settings = split_params(params)
    if not settings.seeds:
        return [resolve_config(params)]
    return [resolve_config(params, seed=s) for s in settings.seeds]


def standalone_command(config: PPOConfig, preset: str | None) -> str:
    """The ``python -m trainables.ppo`` command that trains exactly ``config`` (one seed) on its own.

    It names the environment, preset, method, p, seed and budget, and gives every other field whose value
    differs from what that preset resolves to as ``--set KEY=JSON`` (shell-quoted). p is written as
    ``repr(float(p))``, which reads back as the same float (``p_key``'s 6 significant digits would turn a
    sampled 0.7234567891 into 0.723457, another config).
    """
    import json
    import shlex

    fixed = ("env_id", "method", "subsample_fraction", "seed", "total_steps")
    if preset is None:
        reference = PPOConfig().to_dict()
    else:
        reference = PRESETS[preset](config.env_id, config.subsample_fraction, config.method)
    defaults = PPOConfig().to_dict()
    sets = {k: v for k, v in config.to_dict().items()
            if k not in fixed and reference.get(k, defaults[k]) != v}
    parts = ["python -m trainables.ppo", config.env_id, "--preset", preset or "none", "--method", config.method,
             "--subsample-fraction", repr(float(config.subsample_fraction)), "--seed", str(config.seed),
             "--total-steps", str(config.total_steps)]
    parts += [f"--set {shlex.quote(f'{k}={json.dumps(v)}')}" for k, v in sorted(sets.items())]
    return " ".join(parts)
