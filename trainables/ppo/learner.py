"""The learner a trial drives: S seeds of one configuration behind one interface. Ray-free.

``make_learner(configs)`` picks the implementation: the seed-batched numpy learner for CPU configs
(every forward, backward and optimizer step serves all seeds at once), else the torch ``PPOTrainer`` once
per seed, stepped in turn (CUDA and fp16, which only the torch learner has). Both give, per update,
one row per seed in seed order (docs/metrics.md), ``None`` for a seed that stopped earlier (diverged).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

from trainables.ppo.config import PPOConfig
from trainables.ppo.metrics import Divergence
from trainables.ppo.trainer import PPOTrainer


class Learner(Protocol):
    """What the Tune trainable and the study need of a learner of S seeds."""

    configs: list[PPOConfig]

    @property
    def done(self) -> bool: ...
    @property
    def env_steps(self) -> int: ...
    @property
    def divergence(self) -> list[Divergence | None]: ...
    @property
    def last_eval_return(self) -> list[float]: ...
    @property
    def last_timings(self) -> dict[str, float]: ...
    def train_iteration(self) -> list[dict[str, float] | None]: ...
    def state_dict(self) -> dict[str, Any]: ...
    def load_state_dict(self, state: dict[str, Any]) -> None: ...
    def close(self) -> None: ...


class SerialSeeds:
    """S torch ``PPOTrainer`` runs, one update each per iteration, in seed order."""

    def __init__(self, configs: Sequence[PPOConfig], env_factory: Any = None) -> None:
        self.configs = list(configs)
        self.trainers = [PPOTrainer(c) if env_factory is None else PPOTrainer(c, env_factory) for c in self.configs]

    @property
    def done(self) -> bool:
        return all(t.done for t in self.trainers)

    @property
    def env_steps(self) -> int:
        return max(t.env_steps for t in self.trainers)

    @property
    def divergence(self) -> list[Divergence | None]:
        return [t.divergence for t in self.trainers]

    @property
    def last_eval_return(self) -> list[float]:
        return [t.last_eval_return for t in self.trainers]

    @property
    def last_timings(self) -> dict[str, float]:
        """Seconds of the last iteration by phase (acting, gae, update, eval), summed over the seeds."""
        out: dict[str, float] = {}
        for t in self.trainers:
            for phase, seconds in t.last_timings.items():
                out[phase] = out.get(phase, 0.0) + seconds
        return out

    def train_iteration(self) -> list[dict[str, float] | None]:
        return [None if t.done else t.train_iteration() for t in self.trainers]

    def state_dict(self) -> dict[str, Any]:
        return {"members": [t.state_dict() for t in self.trainers]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for trainer, member in zip(self.trainers, state["members"], strict=True):
            trainer.load_state_dict(member)

    def close(self) -> None:
        for t in self.trainers:
            t.close()


def make_learner(configs: Sequence[PPOConfig], threads: int = 1, env_factory: Any = None) -> Learner:
    """The learner for a trial's seed configs (one per seed, in seed order): the seed-batched numpy
    learner on the CPU, the torch ``PPOTrainer`` per seed for CUDA or fp16 (which only it has).

    ``threads``: the BLAS threads of the seed-batched learner's iterations (the CPUs the trial holds);
    the torch learner uses torch's process-wide setting (``torch.set_num_threads``), set by the caller.
    ``env_factory``: builds the environments (``trainables.envs.env_factory``: a study's env_kwargs and
    registration module; None: ``gym.make(env_id)``); with one, the lockstep environments are not used
    (they reproduce only the registered environments as ``gym.make`` builds them).
    """
    from trainables.ppo.batched import SeedBatchTrainer

    if all(c.device == "cpu" and not c.mixed_precision for c in configs):
        if env_factory is None:
            return SeedBatchTrainer(configs, threads=threads)
        return SeedBatchTrainer(configs, env_factory, lockstep_envs=False, threads=threads)
    return SerialSeeds(configs, env_factory)
