"""The environments of S learners stepped together: one env per member, or one vectorised CartPole.

The seed-batched learner steps every live member's environment once per time step. :class:`GymEnvs` does
that with the members' own gymnasium environments (any env). :class:`CartPoleLockstep` computes the S
CartPole-v1 steps as one set of numpy operations on a (4, S) state (CartPole's dynamics are a dozen
arithmetic operations, so one environment step costs less than the Python call around it; gymnasium's own
``CartPoleVectorEnv`` does the same but resets with one shared RNG and checks its action space every step).
It is used only where it is bit-identical to ``gym.make("CartPole-v1")``:

- every episode is still reset by the member's own ``gym.make`` environment, ``env.reset(seed=...)``,
  whose initial state is copied in, so episode seeding is exactly the single env's;
- the dynamics are ``CartPoleEnv.step``'s (Barto, Sutton and Anderson 1983, Euler integration), the same
  float64 operations in the same order, on arrays instead of numpy scalars (numpy's elementwise results
  do not depend on the array length; ``tests/test_batched_envs.py`` checks trajectories bit for bit);
- the time limit is the registered one (``TimeLimit``: truncated once ``max_episode_steps`` steps have
  been taken), and ``terminated`` and ``truncated`` are reported as gymnasium reports them.

Observations come back as float64 raw observations (S, obs_dim): exact copies of what each env returned,
so that the learner can cast them to float32 (as the single-seed trainer does) or normalise them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit

StepResult = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(rewards (S,) float64, terminated (S,) bool, truncated (S,) bool) of one step of every member."""

_BENIGN_WRAPPERS = (TimeLimit, OrderEnforcing, PassiveEnvChecker)
"""Wrappers that change nothing about an episode's numbers (order checks, a first-step check) apart from
TimeLimit's truncation, which CartPoleLockstep reproduces."""

CARTPOLE_LOCKSTEP_MIN_MEMBERS = 3
"""From this many members on, the vectorised CartPole is faster than S single envs (measured: one
vectorised step ~14 us, one gym.make step ~7 us)."""


def _keep_envs(envs: Sequence[gym.Env], slots: Sequence[int]) -> list[gym.Env]:
    """The envs of ``slots``, in that order; the others are closed."""
    kept = set(slots)
    for i, env in enumerate(envs):
        if i not in kept:
            env.close()
    return [envs[i] for i in slots]


class GymEnvs:
    """One gymnasium environment per member, stepped in a Python loop."""

    def __init__(self, envs: Sequence[gym.Env]) -> None:
        self.envs = list(envs)
        self._steps = [env.step for env in self.envs]
        self._results = self._result_arrays()

    def _result_arrays(self) -> StepResult:
        n = len(self.envs)
        return np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, slot: int, seed: int) -> np.ndarray:
        """Reset member ``slot``'s env with ``seed``; returns its observation."""
        obs, _ = self.envs[slot].reset(seed=seed)
        return obs

    def step(self, actions: Sequence[Any], out: np.ndarray, slots: Sequence[int] | None = None) -> StepResult:
        """Step the members ``slots`` (all when None) with ``actions[slot]``; their next raw observations
        go into ``out[slot]`` (out (S, obs_dim) float64). The returned arrays are reused by the next call;
        entries of members not stepped hold stale values."""
        rewards, terminated, truncated = self._results
        for i in range(len(self.envs)) if slots is None else slots:
            obs, reward, term, trunc, _ = self._steps[i](actions[i])
            out[i] = obs
            rewards[i] = reward
            terminated[i] = term
            truncated[i] = trunc
        return rewards, terminated, truncated

    def replay(self, slot: int, seed: int, actions: Sequence[Any]) -> np.ndarray:
        """Reset member ``slot`` with ``seed`` and take ``actions``; returns the observation reached."""
        obs = self.reset(slot, seed)
        for action in actions:
            obs, *_ = self.envs[slot].step(action)
        return obs

    def keep(self, slots: Sequence[int]) -> None:
        """Keep only the members ``slots``, in that order (the others' envs are closed)."""
        self.envs = _keep_envs(self.envs, slots)
        self._steps = [env.step for env in self.envs]
        self._results = self._result_arrays()

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _wrapper_chain(env: gym.Env) -> list[type]:
    chain = []
    while isinstance(env, gym.Wrapper):
        chain.append(type(env))
        env = env.env
    return chain


def cartpole_lockstep_applies(env: gym.Env) -> bool:
    """True when ``env`` is CartPole as ``gym.make("CartPole-v1")`` builds it: the plain ``CartPoleEnv``
    with the default reward and Euler integration, a TimeLimit, and no wrapper that could change numbers."""
    base = env.unwrapped
    chain = _wrapper_chain(env)
    return (type(base) is CartPoleEnv
            and getattr(base, "_sutton_barto_reward", True) is False
            and base.kinematics_integrator == "euler"
            and TimeLimit in chain
            and all(kind in _BENIGN_WRAPPERS for kind in chain))


def _max_episode_steps(env: gym.Env) -> int:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, TimeLimit):
            return int(env._max_episode_steps)
        env = env.env
    raise ValueError("the environment has no TimeLimit wrapper")


class CartPoleLockstep:
    """S CartPole-v1 environments as one (4, S) float64 state, stepped with one set of numpy operations.

    ``envs`` are the members' own ``gym.make("CartPole-v1")`` environments (see
    :func:`cartpole_lockstep_applies`); they are used for resets only.
    """

    def __init__(self, envs: Sequence[gym.Env]) -> None:
        if not envs or not all(cartpole_lockstep_applies(env) for env in envs):
            raise ValueError("CartPoleLockstep needs gym.make('CartPole-v1')-built environments")
        self.envs = list(envs)
        p = self.envs[0].unwrapped
        # The physical constants are read from gymnasium's env, not restated here.
        self._gravity, self._masspole, self._total_mass = p.gravity, p.masspole, p.total_mass
        self._length, self._polemass_length = p.length, p.polemass_length
        self._tau = p.tau
        self._forces = np.array([-p.force_mag, p.force_mag])
        self._thresholds = np.array([[p.x_threshold], [p.theta_threshold_radians]])
        self.max_episode_steps = _max_episode_steps(self.envs[0])
        self.state = np.zeros((4, len(self.envs)))
        self.elapsed = np.zeros(len(self.envs), dtype=np.int64)
        self._rewards = np.ones(len(self.envs))

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, slot: int, seed: int) -> np.ndarray:
        """Reset member ``slot`` through its own env (the single env's seeding); returns its observation."""
        obs, _ = self.envs[slot].reset(seed=seed)
        self.state[:, slot] = self.envs[slot].unwrapped.state
        self.elapsed[slot] = 0
        return obs

    def _dynamics(self, state: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One Euler step of state (4, k) under actions (k,) in {0, 1}: (new state (4, k), terminated (k,)).

        Every element is computed with CartPoleEnv.step's float64 operations in its order; only the
        bookkeeping around them is vectorised: the force is looked up (exactly +-force_mag), the four
        Euler updates x + tau * x' are one array operation, and |x| > threshold is the env's
        x < -threshold or x > threshold.
        """
        x, x_dot, theta, theta_dot = state
        force = self._forces[actions]
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + self._polemass_length * np.square(theta_dot) * sintheta) / self._total_mass
        thetaacc = (self._gravity * sintheta - costheta * temp) / (
            self._length * (4.0 / 3.0 - self._masspole * np.square(costheta) / self._total_mass))
        xacc = temp - self._polemass_length * thetaacc * costheta / self._total_mass
        rates = np.empty_like(state)
        rates[0] = x_dot
        rates[1] = xacc
        rates[2] = theta_dot
        rates[3] = thetaacc
        rates *= self._tau
        rates += state
        outside = np.abs(rates[0::2]) > self._thresholds
        return rates, np.logical_or(outside[0], outside[1])

    def step(self, actions: Sequence[Any] | np.ndarray, out: np.ndarray,
             slots: Sequence[int] | None = None) -> StepResult:
        """Step every member with ``actions`` (S,) in {0, 1}; next raw observations into ``out`` (S, 4).

        ``slots`` is accepted for the GymEnvs interface: all members are stepped anyway (it costs the
        same), and a caller that names slots ignores the others' results. The rewards array returned is
        shared between calls: read it, do not modify it.
        """
        self.state, terminated = self._dynamics(self.state, np.asarray(actions))
        self.elapsed += 1
        truncated = self.elapsed >= self.max_episode_steps
        # The single env returns np.array(state, dtype=float32); the learner receives it as float64.
        out[:] = self.state.T.astype(np.float32)
        # Reward 1 for every step, the terminating one included (CartPole-v1's default reward).
        return self._rewards, terminated, truncated

    def replay(self, slot: int, seed: int, actions: Sequence[Any]) -> np.ndarray:
        """Reset member ``slot`` with ``seed`` and take ``actions`` with the same dynamics."""
        obs = self.reset(slot, seed)
        state = self.state[:, slot:slot + 1]
        for action in actions:
            state, _ = self._dynamics(state, np.asarray([action]))
        self.state[:, slot] = state[:, 0]
        self.elapsed[slot] = len(actions)
        return state[:, 0].astype(np.float32) if len(actions) else obs

    def keep(self, slots: Sequence[int]) -> None:
        """Keep only the members ``slots``, in that order (the others' envs are closed)."""
        self.envs = _keep_envs(self.envs, slots)
        self.state = self.state[:, list(slots)]
        self.elapsed = self.elapsed[list(slots)]
        self._rewards = np.ones(len(self.envs))

    def close(self) -> None:
        for env in self.envs:
            env.close()


def member_envs(envs: Sequence[gym.Env], lockstep: bool) -> GymEnvs | CartPoleLockstep:
    """The stepping layer for these members' envs: CartPoleLockstep when ``lockstep`` is allowed, the envs
    are gym.make's CartPole-v1 and there are enough of them to gain from it; GymEnvs otherwise."""
    if (lockstep and len(envs) >= CARTPOLE_LOCKSTEP_MIN_MEMBERS
            and all(cartpole_lockstep_applies(env) for env in envs)):
        return CartPoleLockstep(envs)
    return GymEnvs(envs)

