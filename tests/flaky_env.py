"""A real CartPole that fails on demand, for tests of trials that fail for good.

While the file named by ``$FLAKY_ENV_FLAG`` exists, building the environment raises (in whichever process
builds it, a Ray trial worker included); otherwise it is gymnasium's CartPole with its time limit.
Importing this module registers ``FlakyCartPole-v0``; the id ``tests.flaky_env:FlakyCartPole-v0`` makes
``gymnasium.make`` import it in a fresh process.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

FLAG_VARIABLE = "FLAKY_ENV_FLAG"
"""Environment variable naming the flag file."""
ENV_ID = "tests.flaky_env:FlakyCartPole-v0"


class FlakyCartPole(CartPoleEnv):
    """CartPole whose constructor raises RuntimeError while the flag file exists."""

    def __init__(self, **kwargs: Any) -> None:
        flag = os.environ.get(FLAG_VARIABLE)
        if flag and os.path.exists(flag):
            raise RuntimeError(f"FlakyCartPole: failing on purpose while {flag} exists")
        super().__init__(**kwargs)


if "FlakyCartPole-v0" not in gym.registry:
    gym.register("FlakyCartPole-v0", entry_point=FlakyCartPole, max_episode_steps=500)
