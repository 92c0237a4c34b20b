"""A study's environment outside gymnasium's own ids: ``env_kwargs`` for ``gymnasium.make`` and a module
that registers the user's environment. Ray-free; the preflight, the dry run's rate and every trial worker
build their environments through :func:`env_factory`.

- ``env_kwargs``: keyword arguments of ``gymnasium.make(env_id, **env_kwargs)``, ``max_episode_steps``
  (the TimeLimit) included.
- ``env_module``: a module that registers the environment when imported (``gymnasium.register(...)``):
  a dotted name importable everywhere (on ``PYTHONPATH`` of the driver and the workers), or a path to a
  ``.py`` file (the study resolves a relative path against the study file's folder), imported by path in
  every process, so it needs no ``PYTHONPATH``. An env id ``"module:Id"`` does the same through
  gymnasium, for a module on ``PYTHONPATH``.

:func:`return_cap` infers an environment's return bounds where gymnasium's source bounds each step's
reward and a time limit bounds the steps (InvertedPendulum-v5: 1000 steps x [0, 1]): the analysis' ceiling
guard (docs/analysis.md, "Ceilings").
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import math
import importlib.util
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import gymnasium as gym
import numpy as np


@functools.lru_cache(maxsize=None)
def load_env_module(module: str) -> ModuleType:
    """Import ``module`` (a dotted name, or a path ending in ``.py``) once per process."""
    if module.endswith(".py"):
        path = Path(module)
        if not path.is_file():
            raise ImportError(f"no such file: {path}")
        # The same name in every process (hash() of a str differs between processes): an object of a class
        # the file defines pickles by this module name and must unpickle in a Ray worker too.
        name = f"_study_env_{hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:16]}"
        spec = importlib.util.spec_from_file_location(name, path)
        if spec is None or spec.loader is None:
            raise ImportError(f"cannot load {path} as a module")
        loaded = importlib.util.module_from_spec(spec)
        sys.modules[name] = loaded
        try:
            spec.loader.exec_module(loaded)
        except BaseException:
            sys.modules.pop(name, None)
            raise
        return loaded
    return importlib.import_module(module)


def make_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None, env_module: str | None = None) -> gym.Env:
    """``gymnasium.make(env_id, **env_kwargs)`` after importing ``env_module``; ValueError when gymnasium
    cannot make it."""
    if env_module:
        load_env_module(env_module)
    try:
        return gym.make(env_id, **dict(env_kwargs or {}))
    except gym.error.Error as exc:
        raise ValueError(f"cannot make environment '{env_id}': {exc}") from exc


def env_factory(env_kwargs: Mapping[str, Any] | None = None,
                env_module: str | None = None) -> Callable[[str], gym.Env]:
    """The learners' ``env_factory(env_id)`` with these kwargs and module."""
    return functools.partial(_make, env_kwargs=dict(env_kwargs or {}), env_module=env_module)


def _make(env_id: str, env_kwargs: dict[str, Any], env_module: str | None) -> gym.Env:
    return make_env(env_id, env_kwargs, env_module)


# -- return caps ---------------------------------------------------------------------------------------

STEP_REWARD_BOUNDS: Mapping[str, tuple[float, float, frozenset[str]]] = {
    # (lowest, highest) reward of one step, read from gymnasium 1.4's source, and the make() keyword
    # arguments that leave those bounds as they are (any other keyword: no cap is inferred).
    # CartPole-v1: +1 every step, the terminating one included (cartpole.py; sutton_barto_reward=True
    # changes it to 0 / -1, so it is not listed).
    "CartPole-v1": (0.0, 1.0, frozenset()),
    # Acrobot-v1: -1 per step, 0 on the step that reaches the goal (acrobot.py).
    "Acrobot-v1": (-1.0, 0.0, frozenset()),
    # MountainCar-v0: -1 every step (mountain_car.py); 0 is a bound no episode reaches.
    "MountainCar-v0": (-1.0, 0.0, frozenset()),
    # Pendulum-v1: -(theta^2 + 0.1 thdot^2 + 0.001 u^2), theta in [-pi, pi], |thdot| clipped to 8, |u| to 2:
    # in [-16.2736044, 0] (pendulum.py; its docstring states the same bounds); g does not enter it.
    "Pendulum-v1": (-(math.pi ** 2 + 0.1 * 8.0 ** 2 + 0.001 * 2.0 ** 2), 0.0, frozenset({"g"})),
    # InvertedPendulum-v5: int(not terminated), 0 or 1 (inverted_pendulum_v5.py), whatever its arguments.
    "InvertedPendulum-v5": (0.0, 1.0, frozenset({"xml_file", "frame_skip", "reset_noise_scale",
                                                  "default_camera_config"})),
}
"""Per-step reward bounds of the environments whose reward gymnasium's source bounds (gymnasium 1.4
exposes no reward range on the environment itself). Environments with an unbounded shaping or velocity
term (LunarLander, HalfCheetah, Hopper, InvertedDoublePendulum) are not listed: a study declares
``"return_range"`` for them, or the analysis warns when every seed of a p ends at the same best value."""

NEUTRAL_KWARGS: frozenset[str] = frozenset({"max_episode_steps", "render_mode"})
"""``gymnasium.make`` arguments that never change a step's reward (the time limit enters the cap)."""


@dataclass(frozen=True)
class ReturnCap:
    """What the tool can know about an environment's episode return bounds."""

    low: float | None
    high: float | None
    """The bounds (None, None: no cap can be inferred)."""
    why: str
    """How they were inferred, or why none was (one phrase, for the report)."""

    @property
    def known(self) -> bool:
        return self.low is not None and self.high is not None


def return_cap(env_id: str, env_kwargs: Mapping[str, Any] | None = None, env_module: str | None = None) -> ReturnCap:
    """The episode return bounds of ``gymnasium.make(env_id, **env_kwargs)`` where they follow from a time
    limit and a bounded per-step reward: T x (lowest, highest) step reward, T its TimeLimit
    (``spec.max_episode_steps``, after ``env_kwargs``). Environments not in STEP_REWARD_BOUNDS, registered
    by the user's module, with an argument that may change the reward or without a time limit get none.
    Makes the environment once (no step) to read its time limit."""
    kwargs = dict(env_kwargs or {})
    if env_id not in STEP_REWARD_BOUNDS or env_module:
        return ReturnCap(None, None, f"no per-step reward bound is known for {env_id}")
    low, high, neutral = STEP_REWARD_BOUNDS[env_id]
    other = sorted(set(kwargs) - NEUTRAL_KWARGS - neutral)
    if other:
        return ReturnCap(None, None, f"env_kwargs {', '.join(other)} may change {env_id}'s reward")
    env = make_env(env_id, kwargs)
    try:
        steps = env.spec.max_episode_steps if env.spec is not None else None
    finally:
        env.close()
    if not steps:
        return ReturnCap(None, None, f"{env_id} has no time limit (max_episode_steps)")
    return ReturnCap(steps * low, steps * high,
                     f"inferred: time limit {steps} steps x reward per step in [{low:.6g}, {high:.6g}]")


# -- spaces the learners support (here, not in the trainer: the study's preflight checks them without torch)

SUPPORTED_SPACES = ("observations: a flat Box, shape (n,); actions: Discrete(n) starting at 0, or a flat Box, "
                    "shape (n,), with finite bounds")
"""The spaces the learners handle (both read obs_space.shape[0], and squash a Box action into its bounds)."""


def space_problem(obs_space: gym.Space, act_space: gym.Space) -> str | None:
    """What the learners cannot handle in these spaces (None: both supported; see SUPPORTED_SPACES)."""
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        kind = ("an image or other multi-dimensional Box" if isinstance(obs_space, gym.spaces.Box)
                else f"a {type(obs_space).__name__} space")
        return f"observation space {obs_space} is {kind}"
    if isinstance(act_space, gym.spaces.Discrete):
        if int(act_space.start) != 0:
            return f"action space {act_space} starts at {int(act_space.start)}, not 0"
    elif isinstance(act_space, gym.spaces.Box):
        if len(act_space.shape) != 1:
            return f"action space {act_space} is a multi-dimensional Box"
        if not (np.all(np.isfinite(act_space.low)) and np.all(np.isfinite(act_space.high))):
            return f"action space {act_space} has infinite bounds"
    else:
        return f"action space {act_space} is a {type(act_space).__name__} space"
    return None
