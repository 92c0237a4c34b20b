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
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from types import ModuleType
from typing import Any

import gymnasium as gym


@functools.lru_cache(maxsize=None)
def load_env_module(module: str) -> ModuleType:
    """Import ``module`` (a dotted name, or a path ending in ``.py``) once per process."""
    if module.endswith(".py"):
        path = Path(module)
        if not path.is_file():
            raise ImportError(f"no such file: {path}")
        name = f"_study_env_{abs(hash(str(path.resolve())))}"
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
