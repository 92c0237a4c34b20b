"""SeedBatchTrainer's life cycle: config checks, checkpoint round trips that resume exactly, and a member
that diverges stopping alone."""

from __future__ import annotations

import dataclasses
import io
import math
import os

import gymnasium as gym
import numpy as np
import pytest
import torch
from threadpoolctl import threadpool_info, threadpool_limits

from trainables.ppo.batched import PER_MEMBER_FIELDS, SeedBatchTrainer
from trainables.ppo.config import ConfigError, PPOConfig
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import PPOTrainer

CARTPOLE = PPOConfig(rollout_steps=300, minibatch_size=64, total_steps=3000, eval_interval=600, eval_episodes=2)
HOPPER = PPOConfig(**paper_preset("Hopper-v5") | dict(rollout_steps=256, minibatch_size=64, update_epochs=2,
                                                      total_steps=2048, eval_interval=512, eval_episodes=1))


def seeds(config: PPOConfig, *values: int) -> list[PPOConfig]:
    return [dataclasses.replace(config, seed=s) for s in values]


def no_sps(rows: list) -> list:
    return [None if r is None else {k: v for k, v in r.items() if k != "sps"} for r in rows]


def same(a: list, b: list) -> bool:
    def eq(x: dict | None, y: dict | None) -> bool:
        if x is None or y is None:
            return x is None and y is None
        return list(x) == list(y) and all(x[k] == y[k] or (math.isnan(x[k]) and math.isnan(y[k])) for k in x)
    return len(a) == len(b) and all(eq(x, y) for x, y in zip(a, b))


def roundtrip(state: dict) -> dict:
    """Through torch.save / torch.load, as the Tune trainable stores checkpoints."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=False)


# ---------------------------------------------------------------------------------------- configs
def test_members_may_differ_only_in_the_per_member_fields() -> None:
    with pytest.raises(ConfigError, match=r"member 1 has update_epochs=2 but member 0 has update_epochs=1.*"
                                          r"may differ only in seed, actor_lr"):
        SeedBatchTrainer([CARTPOLE, dataclasses.replace(CARTPOLE, update_epochs=2)])
    with pytest.raises(ConfigError, match=r"member 2 has method='subsample'"):
        SeedBatchTrainer([CARTPOLE, CARTPOLE, dataclasses.replace(CARTPOLE, method="subsample",
                                                                  subsample_fraction=0.5)])
    varied = {"seed": 3, "actor_lr": 1e-3, "critic_lr": 1e-3, "clip_coef": 0.3, "ent_coef": 0.0,
              "ent_coef_end": 0.0, "gamma": 0.9, "gae_lambda": 0.9, "actor_max_grad_norm": 0.0,
              "critic_max_grad_norm": 3.0}
    assert set(varied) == set(PER_MEMBER_FIELDS)
    trainer = SeedBatchTrainer([CARTPOLE, dataclasses.replace(CARTPOLE, **varied)])
    assert trainer.seeds == [0, 3]
    trainer.close()


def test_cuda_and_mixed_precision_are_refused_naming_the_torch_trainer() -> None:
    with pytest.raises(ConfigError, match=r"device='cuda'.*CPU only; PPOTrainer"):
        SeedBatchTrainer([dataclasses.replace(CARTPOLE, device="cuda")])
    with pytest.raises(ConfigError, match=r"mixed_precision=True.*PPOTrainer"):
        SeedBatchTrainer([dataclasses.replace(CARTPOLE, device="cuda:0", mixed_precision=True)])
    with pytest.raises(ConfigError, match="at least one member"):
        SeedBatchTrainer([])


def test_dict_configs_and_from_seeds() -> None:
    with pytest.raises(ConfigError, match="did you mean 'rollout_steps'"):
        SeedBatchTrainer([{"rollout_step": 100}])
    trainer = SeedBatchTrainer.from_seeds({"rollout_steps": 200, "minibatch_size": 50}, [4, 7])
    assert trainer.seeds == [4, 7] and len(trainer) == 2 and trainer.config.rollout_steps == 200
    trainer.close()


def test_building_a_batch_leaves_the_global_torch_rng_alone() -> None:
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    SeedBatchTrainer(seeds(CARTPOLE, 0, 1)).close()
    assert torch.equal(torch.rand(3), expected)


def test_training_past_the_budget_raises() -> None:
    trainer = SeedBatchTrainer(seeds(dataclasses.replace(CARTPOLE, total_steps=600), 0, 1))
    trainer.train_iteration()
    rows = trainer.train_iteration()
    assert trainer.done and all(r is not None and "eval_return" in r for r in rows)  # the last update evaluates
    with pytest.raises(RuntimeError, match="training is complete"):
        trainer.train_iteration()


# ---------------------------------------------------------------------------------------- checkpoints
def continue_both(configs: list[PPOConfig], before: int, after: int, lockstep: bool = True) -> tuple[list, list]:
    original = SeedBatchTrainer(configs, lockstep_envs=lockstep)
    for _ in range(before):
        original.train_iteration()
    restored = SeedBatchTrainer.from_state(roundtrip(original.state_dict()), lockstep_envs=lockstep)
    a = [no_sps(original.train_iteration()) for _ in range(after)]
    b = [no_sps(restored.train_iteration()) for _ in range(after)]
    original.close()
    restored.close()
    return a, b


@pytest.mark.parametrize("lockstep", [True, False])
def test_a_restored_batch_continues_identically_mid_episode(lockstep: bool) -> None:
    configs = seeds(dataclasses.replace(CARTPOLE, method="subsample", subsample_fraction=0.75), 0, 1, 2)
    trainer = SeedBatchTrainer(configs)
    for _ in range(4):
        trainer.train_iteration()
    assert any(m.episode_actions for m in trainer.members)  # the running episodes are replayed
    a, b = continue_both(configs, before=4, after=3, lockstep=lockstep)
    assert all(same(x, y) for x, y in zip(a, b))


def test_a_restored_continuous_batch_with_normalisation_continues_identically() -> None:
    config = dataclasses.replace(HOPPER, normalize_observations=True, normalize_rewards=True,
                                 method="random_skip_k", skip_k=2)
    a, b = continue_both(seeds(config, 0, 1), before=2, after=2)
    assert all(same(x, y) for x, y in zip(a, b))


def test_a_restored_batch_keeps_its_diverged_member() -> None:
    configs = seeds(CARTPOLE, 0, 1, 2)
    configs[1] = dataclasses.replace(configs[1], actor_lr=1e6)
    a, b = continue_both(configs, before=2, after=2)
    assert all(same(x, y) for x, y in zip(a, b))
    assert all(rows[1] is None for rows in a)


def test_restoring_into_different_configs_is_refused() -> None:
    state = SeedBatchTrainer(seeds(CARTPOLE, 1, 2)).state_dict()
    other = SeedBatchTrainer(seeds(CARTPOLE, 1, 3))
    with pytest.raises(ValueError, match=r"different member configs.*1: \{'seed': \(2, 3\)\}"):
        other.load_state_dict(state)


# ---------------------------------------------------------------------------------------- divergence
@pytest.mark.parametrize("config, field, metric", [
    (CARTPOLE, "actor_lr", "policy_loss"), (CARTPOLE, "critic_lr", "critic_loss"),
    (HOPPER, "actor_lr", "actor_grad_norm"), (HOPPER, "critic_lr", "critic_loss"),
])
def test_a_diverging_member_stops_and_the_others_are_unchanged(config: PPOConfig, field: str, metric: str) -> None:
    configs = seeds(config, 0, 1, 2)
    configs[1] = dataclasses.replace(configs[1], **{field: 1e6})
    with_it = SeedBatchTrainer(configs)
    without = SeedBatchTrainer([configs[0], configs[2]])
    for update in range(1, 5):
        rows = no_sps(with_it.train_iteration())
        others = no_sps(without.train_iteration())
        assert same([rows[0], rows[2]], others)
        if update == 1:
            # the row of the diverging update is returned as it is, non-finite value included
            assert rows[1] is not None and not all(math.isfinite(v) for v in rows[1].values())
            assert metric not in rows[1] or not math.isfinite(rows[1][metric])  # grad norms are no row metrics
            assert "eval_return" not in rows[1] and "eval_return" in rows[0]  # no evaluation of a diverged member
        else:
            assert rows[1] is None
    divergence = with_it.divergence
    assert divergence[0] is None and divergence[2] is None
    assert divergence[1] is not None and divergence[1].update == 1 and divergence[1].metric == metric
    assert divergence[1].env_steps == config.rollout_steps and not math.isfinite(divergence[1].value)
    # its env is no longer stepped and its parameters are frozen
    assert with_it.member_env_steps == [4 * config.rollout_steps, config.rollout_steps, 4 * config.rollout_steps]
    frozen = with_it.state_dict()["members"][1]["actor"]
    with_it.train_iteration()
    np.testing.assert_array_equal(with_it.state_dict()["members"][1]["actor"], frozen)
    assert not with_it.done


@pytest.mark.parametrize("field", ["actor_lr", "critic_lr"])
def test_divergence_is_named_as_the_torch_trainer_names_it(field: str) -> None:
    config = dataclasses.replace(CARTPOLE, seed=1, **{field: 1e6})
    batched, torch_trainer = SeedBatchTrainer([config]), PPOTrainer(config)
    batched.train_iteration()
    torch_trainer.train_iteration()
    ours, theirs = batched.divergence[0], torch_trainer.divergence
    assert ours is not None and theirs is not None
    assert (ours.update, ours.env_steps, ours.metric) == (theirs.update, theirs.env_steps, theirs.metric)


def test_a_batch_whose_members_all_diverged_is_done() -> None:
    trainer = SeedBatchTrainer(seeds(dataclasses.replace(CARTPOLE, critic_lr=1e6), 0, 1))
    rows = trainer.train_iteration()
    assert all(r is not None for r in rows) and trainer.done
    with pytest.raises(RuntimeError, match="diverged"):
        trainer.train_iteration()


def same_state(a: object, b: object) -> bool:
    """Deep equality of two state dicts: arrays and floats bit for bit (NaN equal to NaN)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same_state(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def test_a_checkpoint_of_a_restored_batch_is_the_one_it_was_restored_from() -> None:
    configs = seeds(CARTPOLE, 0, 1, 2)
    configs[1] = dataclasses.replace(configs[1], actor_lr=1e6)  # diverges in its first update, mid-episode
    trainer = SeedBatchTrainer(configs)
    for _ in range(2):
        trainer.train_iteration()
    saved = trainer.state_dict()
    assert trainer.divergence[1] is not None and saved["members"][1]["episode"]["actions"]
    restored = SeedBatchTrainer.from_state(roundtrip(saved))
    assert same_state(restored.state_dict(), saved)
    trainer.close()
    restored.close()


class BlasThreadsSeen(gym.Wrapper):
    """A real environment that records the BLAS thread limit in force while the learner steps it."""

    seen: list[int] = []

    def step(self, action):  # noqa: ANN001, ANN201
        if not BlasThreadsSeen.seen:
            BlasThreadsSeen.seen.append(max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"))
        return super().step(action)


@pytest.mark.parametrize("threads", [1, 2])
def test_the_blas_threads_of_an_iteration_are_the_trainers_argument(threads: int) -> None:
    if threads > 1 and (os.cpu_count() or 1) < threads:
        pytest.skip(f"needs {threads} CPUs")
    BlasThreadsSeen.seen = []
    with threadpool_limits(limits=1, user_api="blas"):  # the caller's setting does not decide it
        trainer = SeedBatchTrainer(seeds(CARTPOLE, 0), lambda env_id: BlasThreadsSeen(gym.make(env_id)),
                                   threads=threads)
        trainer.train_iteration()
        trainer.close()
    assert BlasThreadsSeen.seen == [threads]
    with pytest.raises(ValueError, match=r"threads=0 must be an integer >= 1"):
        SeedBatchTrainer(seeds(CARTPOLE, 0), threads=0)
