"""The environments of S learners stepped together: one env per member, a vectorised CartPole or Acrobot,
or MuJoCo Hopper / HalfCheetah stepped without gymnasium's per-step Python.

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

:class:`MujocoLockstep` does the same for ``gym.make("Hopper-v5")`` and ``gym.make("HalfCheetah-v5")``.
Their ``step`` is one C call (``mujoco.mj_step`` over ``frame_skip`` substeps, then
``mj_rnePostConstraint``) wrapped in about 30 us of Python per step on the development machine (three
wrappers, the action-shape check, ``_get_obs``, the reward terms and the health check, each on numpy
scalars or 6-element arrays, and an info dict), a quarter of Hopper's step. The lockstep makes the same
two MuJoCo calls on each member's own ``model`` and ``data`` and computes the observation, reward,
termination and truncation of all members as array operations: the same float64 operations in the same
order as ``HopperEnv.step`` / ``HalfCheetahEnv.step`` (the constants are read from each env, so its
keyword arguments are honoured), checked bit for bit against the gym env in ``tests/test_batched_envs.py``.
Resets are the member's own ``env.reset(seed=...)`` on the same ``data``.

:class:`AcrobotLockstep` does for ``gym.make("Acrobot-v1")`` what CartPoleLockstep does for CartPole: its
RK4 step (four evaluations of ``_dsdt``, a few dozen scalar operations each, in Python) as the same float64
operations in the same order on (S,) rows; its settings (``book_or_nips``, torque noise, ``dt``, the link
constants) are honoured, and a subclass or a replaced method falls back to one env per member.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from numpy import pi
from gymnasium.envs.classic_control.acrobot import AcrobotEnv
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
    with the default reward and Euler integration, exactly one TimeLimit, and no wrapper that could change
    numbers."""
    base = env.unwrapped
    chain = _wrapper_chain(env)
    return (type(base) is CartPoleEnv
            and getattr(base, "_sutton_barto_reward", True) is False
            and base.kinematics_integrator == "euler"
            and chain.count(TimeLimit) == 1  # a second one (a user's own limit) is left to gym stepping
            and all(kind in _BENIGN_WRAPPERS for kind in chain))


def _max_episode_steps(env: gym.Env) -> int:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, TimeLimit):
            return int(env._max_episode_steps)
        env = env.env
    raise ValueError("the environment has no TimeLimit wrapper")


class _CartPoleConstants(NamedTuple):
    """CartPole's constants broadcast to k members: (k,) rows, tau (4, k), thresholds (2, k); the int64
    step increment and time limit (k,); a (k, 4) float32 scratch for the observations."""

    polemass_length: np.ndarray
    total_mass: np.ndarray
    gravity: np.ndarray
    masspole: np.ndarray
    length: np.ndarray
    four_thirds: np.ndarray
    tau: np.ndarray
    thresholds: np.ndarray
    one: np.ndarray
    time_limit: np.ndarray
    obs32: np.ndarray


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
        self._constant_arrays: dict[int, _CartPoleConstants] = {}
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

    def _constants(self, k: int) -> _CartPoleConstants:
        """The physical constants as arrays of k members' width (an operation between two arrays costs
        about 0.3 us here, one with a Python float operand 0.5-0.7 us, and the step is ~30 of them)."""
        constants = self._constant_arrays.get(k)
        if constants is None:
            row = [np.full(k, v) for v in (self._polemass_length, self._total_mass, self._gravity,
                                           self._masspole, self._length, 4.0 / 3.0)]
            constants = self._constant_arrays[k] = _CartPoleConstants(
                *row, np.full((4, k), self._tau), np.repeat(self._thresholds, k, axis=1),
                np.ones(k, dtype=np.int64), np.full(k, self.max_episode_steps, dtype=np.int64),
                np.zeros((k, 4), dtype=np.float32))
        return constants

    def _dynamics(self, state: np.ndarray, actions: np.ndarray, c: _CartPoleConstants
                  ) -> tuple[np.ndarray, np.ndarray]:
        """One Euler step of state (4, k) under actions (k,) in {0, 1} with ``c = self._constants(k)``:
        (new state (4, k), terminated (k,)).

        Every element is computed with CartPoleEnv.step's float64 operations in its order (a + b and
        a * b are commutative in IEEE arithmetic, so an operand may come first or second; np.square(x) is
        x * x); only the bookkeeping around them is vectorised: the force is looked up (exactly
        +-force_mag), the four Euler updates x + tau * x' are one array operation, and |x| > threshold is
        the env's x < -threshold or x > threshold.
        """
        theta, theta_dot = state[2], state[3]
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        # temp = (force + polemass_length * theta_dot^2 * sintheta) / total_mass
        temp = theta_dot * theta_dot
        temp *= c.polemass_length
        temp *= sintheta
        temp += self._forces[actions]
        temp /= c.total_mass
        # thetaacc = (gravity * sintheta - costheta * temp)
        #            / (length * (4 / 3 - masspole * costheta^2 / total_mass))
        numerator = sintheta * c.gravity
        numerator -= costheta * temp
        denominator = costheta * costheta
        denominator *= c.masspole
        denominator /= c.total_mass
        denominator = c.four_thirds - denominator
        denominator *= c.length
        rates = np.empty_like(state)
        thetaacc = np.divide(numerator, denominator, out=rates[3])
        # xacc = temp - polemass_length * thetaacc * costheta / total_mass
        correction = thetaacc * c.polemass_length
        correction *= costheta
        correction /= c.total_mass
        np.subtract(temp, correction, out=rates[1])
        rates[0::2] = state[1::2]  # x_dot, theta_dot
        rates *= c.tau
        rates += state
        outside = np.abs(rates[0::2]) > c.thresholds
        return rates, outside[0] | outside[1]

    def step(self, actions: Sequence[Any] | np.ndarray, out: np.ndarray,
             slots: Sequence[int] | None = None) -> StepResult:
        """Step every member with ``actions`` (S,) in {0, 1}; next raw observations into ``out`` (S, 4).

        ``slots`` is accepted for the GymEnvs interface: all members are stepped anyway (it costs the
        same), and a caller that names slots ignores the others' results. The rewards array returned is
        shared between calls: read it, do not modify it.
        """
        c = self._constants(len(self.envs))
        self.state, terminated = self._dynamics(self.state, np.asarray(actions), c)
        self.elapsed += c.one
        truncated = self.elapsed >= c.time_limit
        # The single env returns np.array(state, dtype=float32); the learner receives it as float64.
        c.obs32[...] = self.state.T
        out[...] = c.obs32
        # Reward 1 for every step, the terminating one included (CartPole-v1's default reward).
        return self._rewards, terminated, truncated

    def replay(self, slot: int, seed: int, actions: Sequence[Any]) -> np.ndarray:
        """Reset member ``slot`` with ``seed`` and take ``actions`` with the same dynamics."""
        obs = self.reset(slot, seed)
        state, one = self.state[:, slot:slot + 1], self._constants(1)
        for action in actions:
            state, _ = self._dynamics(state, np.asarray([action]), one)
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


def _mujoco_classes() -> tuple[type, ...]:
    """The MuJoCo env classes MujocoLockstep reproduces (none when gymnasium's MuJoCo envs cannot load)."""
    try:
        from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
        from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
    except ImportError:  # pragma: no cover - mujoco is a dependency
        return ()
    return HopperEnv, HalfCheetahEnv


def mujoco_lockstep_applies(env: gym.Env) -> bool:
    """True when ``env`` is Hopper-v5 or HalfCheetah-v5 as ``gym.make`` builds them: the plain v5 class
    (any keyword arguments), no rendering, exactly one TimeLimit, and no wrapper that could change numbers."""
    base = env.unwrapped
    if not type(base).__module__.startswith("gymnasium.envs.mujoco."):
        return False  # decided without importing MuJoCo (about 20 MiB) for every other env
    chain = _wrapper_chain(env)
    return (type(base) in _mujoco_classes()
            and base.render_mode is None
            and chain.count(TimeLimit) == 1  # a second one (a user's own limit) is left to gym stepping
            and all(kind in _BENIGN_WRAPPERS for kind in chain))


class MujocoLockstep:
    """S Hopper-v5 or S HalfCheetah-v5 environments (one kind), stepped as ``MujocoEnv.step`` steps them,
    with the per-step arithmetic around the MuJoCo calls done for all members at once.

    ``envs`` are the members' own ``gym.make`` environments (see :func:`mujoco_lockstep_applies`); their
    ``model`` and ``data`` are stepped directly and they reset themselves.
    """

    def __init__(self, envs: Sequence[gym.Env]) -> None:
        kinds = {type(env.unwrapped) for env in envs}
        if not envs or len(kinds) != 1 or not all(mujoco_lockstep_applies(env) for env in envs):
            raise ValueError("MujocoLockstep needs gym.make-built Hopper-v5 or HalfCheetah-v5 environments "
                             "of one kind")
        self.envs = list(envs)
        base = self.envs[0].unwrapped
        self._hopper = type(base).__name__ == "HopperEnv"
        # The constants are read from the env (its keyword arguments honoured); every member's must agree.
        if not self.same_settings(self.envs):
            raise ValueError("MujocoLockstep needs members whose environments have the same settings")
        (self._frame_skip, self._dt, self._forward_weight, self._ctrl_weight, self._exclude_x,
         self._healthy_reward, self._terminate_unhealthy, self._state_range, self._z_range,
         self._angle_range) = self._constants(base)
        self.max_episode_steps = _max_episode_steps(self.envs[0])
        self.elapsed = np.zeros(len(self.envs), dtype=np.int64)
        self._bind()

    @classmethod
    def same_settings(cls, envs: Sequence[gym.Env]) -> bool:
        """Whether these envs' step constants (frame skip, reward weights, health ranges, time limit) all
        agree."""
        constants = [(cls._constants(env.unwrapped), _max_episode_steps(env)) for env in envs]
        return all(c == constants[0] for c in constants[1:])

    @staticmethod
    def _constants(base: Any) -> tuple[Any, ...]:
        hopper = type(base).__name__ == "HopperEnv"
        return (base.frame_skip, base.dt, base._forward_reward_weight, base._ctrl_cost_weight,
                base._exclude_current_positions_from_observation,
                base._healthy_reward if hopper else None, base._terminate_when_unhealthy if hopper else None,
                tuple(base._healthy_state_range) if hopper else None,
                tuple(base._healthy_z_range) if hopper else None,
                tuple(base._healthy_angle_range) if hopper else None)

    def _bind(self) -> None:
        import mujoco  # only the MuJoCo layer needs it (gymnasium's MuJoCo envs have imported it already)

        self._mj_step, self._mj_rne = mujoco.mj_step, mujoco.mj_rnePostConstraint
        bases = [env.unwrapped for env in self.envs]
        self._sims = [(b.model, b.data) for b in bases]
        n, nq, nv = len(bases), bases[0].model.nq, bases[0].model.nv
        self._qpos = np.zeros((n, nq))
        self._qvel = np.zeros((n, nv))
        self._x_before = np.zeros(n)
        self._terminated = np.zeros(n, dtype=bool)

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, slot: int, seed: int) -> np.ndarray:
        """Reset member ``slot`` through its own env (the single env's seeding); returns its observation."""
        obs, _ = self.envs[slot].reset(seed=seed)
        self.elapsed[slot] = 0
        return obs

    def step(self, actions: np.ndarray, out: np.ndarray, slots: Sequence[int] | None = None) -> StepResult:
        """Step the members ``slots`` (all when None) with ``actions[slot]`` (float64 env actions); their
        next raw observations go into ``out[slot]``. The returned arrays are reused by the next call;
        entries of members not stepped hold stale values."""
        mj_step, mj_rne = self._mj_step, self._mj_rne
        qpos, qvel, x_before, frame_skip = self._qpos, self._qvel, self._x_before, self._frame_skip
        sims = self._sims
        for i in range(len(sims)) if slots is None else slots:
            model, data = sims[i]
            x_before[i] = data.qpos[0]
            data.ctrl[:] = actions[i]
            mj_step(model, data, nstep=frame_skip)
            mj_rne(model, data)
            qpos[i] = data.qpos
            qvel[i] = data.qvel
        # MujocoEnv.step: x_velocity = (x_after - x_before) / dt; forward reward = weight * x_velocity;
        # control cost = weight * sum(square(action)) (numpy sums a short row left to right, as here).
        forward = self._forward_weight * ((qpos[:, 0] - x_before) / self._dt)
        ctrl_cost = self._ctrl_weight * np.add.reduce(np.square(actions), axis=1)
        start = 1 if self._exclude_x else 0
        width = qpos.shape[1] - start
        obs = out if slots is None else np.empty_like(out)
        obs[:, :width] = qpos[:, start:]
        if self._hopper:
            # HopperEnv: the velocities clipped to [-10, 10] in the observation; healthy when every entry
            # of state_vector()[2:] (qpos[2:], the unclipped qvel) and z = qpos[1], angle = qpos[2] lie
            # strictly inside their ranges; reward = (forward + healthy * healthy_reward) - ctrl_cost.
            np.clip(qvel, -10, 10, out=obs[:, width:])
            (min_state, max_state), (min_z, max_z), (min_angle, max_angle) = (
                self._state_range, self._z_range, self._angle_range)
            state = np.concatenate((qpos[:, 2:], qvel), axis=1)
            healthy = np.logical_and(min_state < state, state < max_state).all(axis=1)
            z, angle = qpos[:, 1], qpos[:, 2]
            healthy &= (min_z < z) & (z < max_z)
            healthy &= (min_angle < angle) & (angle < max_angle)
            rewards = (forward + healthy * self._healthy_reward) - ctrl_cost
            terminated = np.logical_and(~healthy, bool(self._terminate_unhealthy), out=self._terminated)
        else:
            # HalfCheetahEnv: reward = forward - ctrl_cost; it never terminates.
            obs[:, width:] = qvel
            rewards = forward - ctrl_cost
            terminated = self._terminated
        if slots is None:
            self.elapsed += 1
        else:
            out[slots] = obs[slots]
            self.elapsed[slots] += 1
        truncated = self.elapsed >= self.max_episode_steps
        return rewards, terminated, truncated

    def replay(self, slot: int, seed: int, actions: Sequence[Any]) -> np.ndarray:
        """Reset member ``slot`` with ``seed`` and take ``actions`` with the same stepping."""
        obs = self.reset(slot, seed)
        out = np.zeros((len(self.envs), len(obs)))
        out[slot] = obs
        for action in actions:
            batch = np.zeros((len(self.envs), len(action)))
            batch[slot] = action
            self.step(batch, out, [slot])
        return out[slot].copy()

    def keep(self, slots: Sequence[int]) -> None:
        """Keep only the members ``slots``, in that order (the others' envs are closed)."""
        self.envs = _keep_envs(self.envs, slots)
        self.elapsed = self.elapsed[list(slots)]
        self._bind()

    def close(self) -> None:
        for env in self.envs:
            env.close()


ACROBOT_LOCKSTEP_MIN_MEMBERS = 2
"""From this many members on, the vectorised Acrobot is faster than S single envs (measured: one
vectorised step of a few members ~60-90 us, one gym.make step ~35 us)."""

_ACROBOT_SETTINGS = ("dt", "LINK_MASS_1", "LINK_MASS_2", "LINK_LENGTH_1", "LINK_COM_POS_1", "LINK_COM_POS_2",
                     "LINK_MOI", "MAX_VEL_1", "MAX_VEL_2", "torque_noise_max", "book_or_nips")
"""The AcrobotEnv attributes its step reads (class constants a user may override on the instance)."""

_ACROBOT_GRAVITY = 9.8
"""AcrobotEnv._dsdt's g, a literal in its code (not an attribute)."""


def acrobot_lockstep_applies(env: gym.Env) -> bool:
    """True when ``env`` is Acrobot as ``gym.make("Acrobot-v1")`` builds it: the plain ``AcrobotEnv``
    (its step, dynamics, termination and observation not replaced on the instance), no rendering, a
    TimeLimit, and no wrapper that could change numbers. Its settings (``book_or_nips``, the torque noise,
    ``dt``, the link constants) may be changed: AcrobotLockstep honours them."""
    base = env.unwrapped
    chain = _wrapper_chain(env)
    return (type(base) is AcrobotEnv
            and base.render_mode is None
            and not {"step", "_dsdt", "_terminal", "_get_ob", "reset"} & vars(base).keys()
            and TimeLimit in chain
            and all(kind in _BENIGN_WRAPPERS for kind in chain))


def _acrobot_settings(env: gym.Env) -> tuple[Any, ...]:
    base = env.unwrapped
    return (*(getattr(base, name) for name in _ACROBOT_SETTINGS), tuple(base.AVAIL_TORQUE),
            _max_episode_steps(env))


class _AcrobotConstants(NamedTuple):
    """AcrobotEnv's constant subexpressions, each computed as its step computes it (Python floats, left to
    right), broadcast to k members as (k,) arrays; None for a factor that is exactly 1.0 (x * 1.0 is x,
    so the multiplication is skipped). RK4's step coefficients as (4, k) arrays whose third row is negated
    (the derivative of dtheta1 is kept negated, see AcrobotLockstep._derivs)."""

    d1_cos: np.ndarray | None    # 2 * l1 * lc2
    d1_sum: np.ndarray           # l1**2 + lc2**2
    m2: np.ndarray | None
    d1_first: np.ndarray         # m1 * lc1**2
    inertia1: np.ndarray
    inertia2: np.ndarray
    d2_first: np.ndarray         # lc2**2
    shifts: np.ndarray           # (3, k): 0.0, pi / 2.0, pi / 2
    arguments: np.ndarray        # (3, k) scratch for the cosines' arguments
    cos_factors: np.ndarray      # (3, k): l1 * lc2, m2 * lc2 * g, (m1 * lc1 + m2 * l1) * g
    square_factors: np.ndarray   # (2, k): m2 * l1 * lc2, -m2 * l1 * lc2
    phi1_product: np.ndarray | None  # 2 * m2 * l1 * lc2
    denominator: np.ndarray      # m2 * lc2**2 + I2
    half_step: np.ndarray        # (4, k): dt / 2.0, the third row negated
    full_step: np.ndarray        # (4, k): dt
    sixth_step: np.ndarray       # (4, k): dt / 6.0
    pi: np.ndarray               # (2, k)
    minus_pi: np.ndarray         # (2, k)
    low: np.ndarray              # (2, k): -MAX_VEL_1, -MAX_VEL_2
    high: np.ndarray             # (2, k)
    minus_one: np.ndarray        # (k,)
    one: np.ndarray              # (k,) int64
    time_limit: np.ndarray       # (k,) int64
    obs32: np.ndarray            # (k, 6) float32 scratch
    rates: tuple[np.ndarray, ...]  # four (4, k) buffers for RK4's k1..k4


class AcrobotLockstep:
    """S Acrobot-v1 environments as one (4, S) float64 state, integrated with one set of numpy operations.

    ``envs`` are the members' own ``gym.make("Acrobot-v1")`` environments (see
    :func:`acrobot_lockstep_applies`); they are used for resets and, with torque noise, for its draws.
    gymnasium's ``AcrobotEnv.step`` integrates one step of ``dt`` with a fourth-order Runge-Kutta step
    (``rk4``) of ``_dsdt`` in Python on numpy scalars (~35 us per step here, most of it Python); the
    lockstep does the same float64 operations in the same order on (S,) rows, so every member's numbers
    are the single env's bit for bit (``tests/test_batched_envs.py``):

    - ``x ** 2`` on a numpy scalar is C's ``pow(x, 2.0)``, which differs from ``x * x`` in the last bit
      for some x; ``np.float_power(x, 2.0)`` calls the same ``pow`` elementwise (``np.power`` on arrays
      squares instead), so it is used for every square;
    - ``cos`` and ``sin`` are the same numpy ufunc loops on a scalar or an array;
    - ``bound`` (``min(max(x, m), M)``) is ``np.minimum(np.maximum(x, m), M)`` and ``wrap``'s loops run
      per element until no element is outside the range;
    - the settings (``book_or_nips``, ``torque_noise_max``, ``dt``, link masses, lengths and inertia, the
      velocity bounds and torques) are read from the env when the layer is built and must agree between
      members; with torque noise each stepped member draws its noise from its own env's ``np_random``, as
      the env does.
    """

    def __init__(self, envs: Sequence[gym.Env]) -> None:
        if not envs or not all(acrobot_lockstep_applies(env) for env in envs):
            raise ValueError("AcrobotLockstep needs gym.make('Acrobot-v1')-built environments")
        if not self.same_settings(envs):
            raise ValueError("AcrobotLockstep needs members whose environments have the same settings")
        self.envs = list(envs)
        base = self.envs[0].unwrapped
        self._nips = base.book_or_nips == "nips"
        self._noise = float(base.torque_noise_max)
        self._torques = np.array(base.AVAIL_TORQUE, dtype=np.float64)
        self._unit_torques = self._torques.tolist() == [-1.0, 0.0, 1.0]
        self.max_episode_steps = _max_episode_steps(self.envs[0])
        self._constant_arrays: dict[int, _AcrobotConstants] = {}
        self.state = np.zeros((4, len(self.envs)))
        self.elapsed = np.zeros(len(self.envs), dtype=np.int64)

    @staticmethod
    def same_settings(envs: Sequence[gym.Env]) -> bool:
        """Whether these envs' step settings and time limits all agree."""
        settings = [_acrobot_settings(env) for env in envs]
        return all(s == settings[0] for s in settings[1:])

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, slot: int, seed: int) -> np.ndarray:
        """Reset member ``slot`` through its own env (the single env's seeding); returns its observation."""
        obs, _ = self.envs[slot].reset(seed=seed)
        self.state[:, slot] = self.envs[slot].unwrapped.state  # float32, exactly representable
        self.elapsed[slot] = 0
        return obs

    def _constants(self, k: int) -> _AcrobotConstants:
        """The constants as arrays of k members' width (an operation between two arrays is cheaper than
        one with a Python float operand)."""
        constants = self._constant_arrays.get(k)
        if constants is not None:
            return constants
        b = self.envs[0].unwrapped
        m1, m2, l1 = b.LINK_MASS_1, b.LINK_MASS_2, b.LINK_LENGTH_1
        lc1, lc2, i1, i2, g = b.LINK_COM_POS_1, b.LINK_COM_POS_2, b.LINK_MOI, b.LINK_MOI, _ACROBOT_GRAVITY

        def row(value: float) -> np.ndarray:
            return np.full(k, value)

        def rows(*values: float) -> np.ndarray:
            return np.repeat(np.array(values)[:, None], k, axis=1)

        def factor(value: float) -> np.ndarray | None:
            return None if value == 1.0 else np.full(k, value)

        def step(value: float) -> np.ndarray:
            return np.repeat(np.array([[value], [value], [-value], [value]]), k, axis=1)

        dt = b.dt - 0  # rk4's t[1] - t[0] with t = [0, dt]
        constants = self._constant_arrays[k] = _AcrobotConstants(
            d1_cos=factor(2 * l1 * lc2), d1_sum=row(l1**2 + lc2**2), m2=factor(m2), d1_first=row(m1 * lc1**2),
            inertia1=row(i1), inertia2=row(i2), d2_first=row(lc2**2),
            shifts=rows(0.0, pi / 2.0, pi / 2), arguments=np.zeros((3, k)),
            cos_factors=rows(l1 * lc2, m2 * lc2 * g, (m1 * lc1 + m2 * l1) * g),
            square_factors=rows(m2 * l1 * lc2, -m2 * l1 * lc2),
            phi1_product=factor(2 * m2 * l1 * lc2), denominator=row(m2 * lc2**2 + i2),
            half_step=step(dt / 2.0), full_step=step(dt), sixth_step=step(dt / 6.0),
            pi=np.full((2, k), pi), minus_pi=np.full((2, k), -pi),
            low=np.repeat([[-b.MAX_VEL_1], [-b.MAX_VEL_2]], k, axis=1),
            high=np.repeat([[b.MAX_VEL_1], [b.MAX_VEL_2]], k, axis=1), minus_one=row(-1.0),
            one=np.ones(k, dtype=np.int64), time_limit=np.full(k, self.max_episode_steps, dtype=np.int64),
            obs32=np.zeros((k, 6), dtype=np.float32), rates=tuple(np.zeros((4, k)) for _ in range(4)))
        return constants

    def _derivs(self, y: np.ndarray, torque: np.ndarray, c: _AcrobotConstants, rates: np.ndarray) -> np.ndarray:
        """AcrobotEnv._dsdt at the states y (4, k) under ``torque`` (k,): the derivatives (4, k), the third
        (ddtheta1) negated. Each line is _dsdt's expression with its operations in Python's order; an
        exactly-1.0 factor is skipped. ddtheta1 = -(d2 * ddtheta2 + phi1) / d1 is kept as
        (d2 * ddtheta2 + phi1) / d1: IEEE rounding is symmetric, so it is the exact negation, and the
        negated rows of the step coefficients give RK4's y0 + h * ddtheta1 bit for bit. The derivatives go
        into ``rates`` (4, k), which is returned."""
        theta1, theta2, dtheta1, dtheta2 = y
        square = np.float_power
        # The three cosines in one call on (3, k) arguments: theta2 (- 0.0, exact), theta1 + theta2 -
        # pi / 2.0 and theta1 - pi / 2; then the three constant factors of l1 * lc2 * cos(theta2) (d2),
        # m2 * lc2 * g * cos(...) (phi2) and (m1 * lc1 + m2 * l1) * g * cos(...) (phi1) in one product
        # (a factor 1.0 multiplies exactly).
        arguments = c.arguments
        arguments[0] = theta2
        arguments[1] = theta1 + theta2
        arguments[2] = theta1
        arguments -= c.shifts
        cosines = np.cos(arguments)
        cos2, sin2 = cosines[0], np.sin(theta2)
        d2_cos, phi2, phi1_cos = cosines * c.cos_factors
        # dtheta1**2, dtheta2**2 in one call (float_power's set-up is ~1 us), times m2 * l1 * lc2 (the book
        # term) and -m2 * l1 * lc2 (phi1)
        book, phi1 = square(y[2:], 2.0) * c.square_factors
        # d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * cos(theta2)) + I1 + I2
        d1 = _times(_times(cos2, c.d1_cos) + c.d1_sum, c.m2) + c.d1_first
        d1 += c.inertia1
        d1 += c.inertia2
        # d2 = m2 * (lc2**2 + l1 * lc2 * cos(theta2)) + I2
        d2 = _times(d2_cos + c.d2_first, c.m2) + c.inertia2
        # phi2 = m2 * lc2 * g * cos(theta1 + theta2 - pi / 2.0)
        # phi1 = -m2 * l1 * lc2 * dtheta2**2 * sin(theta2) - 2 * m2 * l1 * lc2 * dtheta2 * dtheta1 * sin(theta2)
        #        + (m1 * lc1 + m2 * l1) * g * cos(theta1 - pi / 2) + phi2
        phi1 *= sin2
        phi1 -= (_times(dtheta2, c.phi1_product) * dtheta1) * sin2
        phi1 += phi1_cos
        phi1 += phi2
        # book: (a + d2 / d1 * phi1 - m2 * l1 * lc2 * dtheta1**2 * sin(theta2) - phi2)
        # nips: (a + d2 / d1 * phi1 - phi2); both over (m2 * lc2**2 + I2 - d2**2 / d1)
        numerator = (d2 / d1) * phi1 + torque
        if not self._nips:
            book *= sin2
            numerator -= book
        numerator -= phi2
        rates[:2] = y[2:]
        ddtheta2 = np.divide(numerator, c.denominator - square(d2, 2.0) / d1, out=rates[3])
        np.divide(d2 * ddtheta2 + phi1, d1, out=rates[2])
        return rates

    def _advance(self, state: np.ndarray, actions: np.ndarray, c: _AcrobotConstants,
                 noise_envs: Sequence[tuple[int, gym.Env]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One AcrobotEnv.step of the states (4, k) under ``actions`` (k,): (new state (4, k), its cos and
        sin of theta1 and theta2 (2, k) each, for the observation)."""
        # AVAIL_TORQUE[a]; for the default [-1.0, 0.0, +1] that is a - 1.0 exactly (one ufunc call is
        # cheaper than an indexed read)
        torque = actions - 1.0 if self._unit_torques else self._torques[actions]
        for i, env in noise_envs:  # torque += np_random.uniform(-noise, noise), one draw per stepped env
            torque[i] += env.unwrapped.np_random.uniform(-self._noise, self._noise)
        # rk4(_dsdt, [s, torque], [0, dt]): one step; the torque's derivative is 0, so it stays torque.
        r1, r2, r3, r4 = c.rates
        k1 = self._derivs(state, torque, c, r1)
        k2 = self._derivs(state + c.half_step * k1, torque, c, r2)
        k3 = self._derivs(state + c.half_step * k2, torque, c, r3)
        k4 = self._derivs(state + c.full_step * k3, torque, c, r4)
        # y0 + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4); 2 * k is k + k exactly
        total = k1 + (k2 + k2)
        total += k3 + k3
        total += k4
        new = state + c.sixth_step * total
        # wrap(ns[0], -pi, pi), wrap(ns[1], -pi, pi): while x > pi: x -= 2 pi; then while x < -pi: x += 2 pi
        angles = new[:2]
        for sign in (1.0, -1.0):
            while True:
                outside = angles > c.pi if sign > 0 else angles < c.minus_pi
                if not outside.any():
                    break
                angles[outside] -= sign * (pi - -pi)
        # bound(ns[2], -MAX_VEL_1, MAX_VEL_1), bound(ns[3], ...): min(max(x, m), M)
        np.minimum(np.maximum(new[2:], c.low), c.high, out=new[2:])
        return new, np.cos(new[:2]), np.sin(new[:2])

    def _observe(self, new: np.ndarray, cos: np.ndarray, sin: np.ndarray, c: _AcrobotConstants,
                 out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The observations of the states ``new`` into ``out`` (k, 6) (AcrobotEnv._get_ob: float32 of
        [cos, sin of theta1, cos, sin of theta2, the velocities]); returns (rewards, terminated)."""
        obs32 = c.obs32
        obs32[:, 0:4:2] = cos.T
        obs32[:, 1:4:2] = sin.T
        obs32[:, 4:] = new[2:].T
        out[...] = obs32
        # terminal: -cos(s[0]) - cos(s[1] + s[0]) > 1.0, i.e. (cos(s[0]) + cos(s[1] + s[0])) < -1.0
        # exactly (IEEE rounding is symmetric); reward -1.0, or 0.0 on the terminating step.
        terminated = (cos[0] + np.cos(new[1] + new[0])) < c.minus_one
        return terminated - 1.0, terminated

    def step(self, actions: Sequence[Any] | np.ndarray, out: np.ndarray,
             slots: Sequence[int] | None = None) -> StepResult:
        """Step every member with ``actions`` (S,) in {0, 1, 2}; next raw observations into ``out`` (S, 6).

        ``slots`` is accepted for the GymEnvs interface: all members are stepped anyway (it costs the
        same; with torque noise only the members of ``slots`` draw it), and a caller that names slots
        ignores the others' results."""
        c = self._constants(len(self.envs))
        noise_envs: list[tuple[int, gym.Env]] = []
        if self._noise > 0:
            noise_envs = [(i, self.envs[i]) for i in (range(len(self.envs)) if slots is None else slots)]
        self.state, cos, sin = self._advance(self.state, np.asarray(actions), c, noise_envs)
        rewards, terminated = self._observe(self.state, cos, sin, c, out)
        self.elapsed += c.one
        return rewards, terminated, self.elapsed >= c.time_limit

    def replay(self, slot: int, seed: int, actions: Sequence[Any]) -> np.ndarray:
        """Reset member ``slot`` with ``seed`` and take ``actions`` with the same dynamics."""
        obs = self.reset(slot, seed)
        state, one = self.state[:, slot:slot + 1], self._constants(1)
        noise_envs = [(0, self.envs[slot])] if self._noise > 0 else []
        for action in actions:
            state, cos, sin = self._advance(state, np.asarray([action]), one, noise_envs)
        self.state[:, slot] = state[:, 0]
        self.elapsed[slot] = len(actions)
        if not len(actions):
            return obs
        row = np.zeros((1, 6))
        self._observe(state, cos, sin, one, row)
        return row[0].astype(np.float32)

    def keep(self, slots: Sequence[int]) -> None:
        """Keep only the members ``slots``, in that order (the others' envs are closed)."""
        self.envs = _keep_envs(self.envs, slots)
        self.state = self.state[:, list(slots)]
        self.elapsed = self.elapsed[list(slots)]

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _times(x: np.ndarray, factor: np.ndarray | None) -> np.ndarray:
    """x * factor; x itself where the factor is exactly 1.0 (None)."""
    return x if factor is None else x * factor


EnvLayer = GymEnvs | CartPoleLockstep | MujocoLockstep | AcrobotLockstep


def member_envs(envs: Sequence[gym.Env], lockstep: bool) -> EnvLayer:
    """The stepping layer for these members' envs: where ``lockstep`` is allowed, CartPoleLockstep for
    gym.make's CartPole-v1 and AcrobotLockstep for its Acrobot-v1 when there are enough members to gain
    from it, MujocoLockstep for gym.make's
    Hopper-v5 or HalfCheetah-v5 (any number: it saves gymnasium's per-step Python even for one); GymEnvs
    otherwise."""
    if lockstep and envs:
        if len(envs) >= CARTPOLE_LOCKSTEP_MIN_MEMBERS and all(cartpole_lockstep_applies(env) for env in envs):
            return CartPoleLockstep(envs)
        if (len(envs) >= ACROBOT_LOCKSTEP_MIN_MEMBERS and all(acrobot_lockstep_applies(env) for env in envs)
                and AcrobotLockstep.same_settings(envs)):
            return AcrobotLockstep(envs)
        if (all(mujoco_lockstep_applies(env) for env in envs)
                and len({type(env.unwrapped) for env in envs}) == 1 and MujocoLockstep.same_settings(envs)):
            return MujocoLockstep(envs)
    return GymEnvs(envs)

